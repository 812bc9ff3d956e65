"""The transcribed PDE itself as the step model: backward-Euler residuals as equality constraints.

At build time the residual as the backend's expressions is compared with the plant's numpy step residual
at a few random points (`transcribers.guard`): a plant whose physics differs off numpy is refused."""

from __future__ import annotations

from ..interfaces.embedding import Embedding, RolloutModel, chained_sensitivities
from ..transcribers.guard import compare_with_step_residual, stated_on


class MechanisticEmbedding(Embedding):
    NAME = "mechanistic"
    DESCRIPTION = "the plant's discretized PDE as algebraic constraints (no surrogate)"
    PROVIDES = frozenset({"step-constraints", "pde-model", "rollout-model"})
    #: measured with benchmarks/bench_linear_solvers.py (docs/benchmarks.md, "Linear solvers")
    SOLVER_HINTS = {"linear_solver": "mumps", "mumps_ordering": "auto"}

    def add_step_model(self, builder, plant, surrogate, x_next, x, u):
        ops = builder.ops
        builder.add_step_equalities(
            "pde_step", lambda xn, xk, uk: plant.step_residual(xn, xk, uk, ops).ravel(), x_next, x, u
        )
        stated = stated_on(plant, ops)  # the guard: the backend's expressions are the numpy physics
        if stated is not None:
            compare_with_step_residual(plant, stated, f"the mechanistic step equations on {ops.name} arrays")

    def predict_step(self, plant, surrogate, x, u):
        return plant.predict_step(x, u)

    def rollout_model(self, plant, surrogate):
        return PlantRollout(plant)


class PlantRollout(RolloutModel):
    """The plant's own model over the horizon (`Plant.simulate_horizon`); derivatives from its per-step
    sensitivities, chained (a method-of-lines plant integrates the states beside them, so given states
    would save nothing)."""

    def __init__(self, plant):
        self.plant = plant

    def rollout(self, x0, u_steps):
        return self.plant.simulate_horizon(x0, u_steps)

    def rollout_jacobian(self, x0, u_steps, states=None):
        states, a, b = self.plant.simulate_horizon_with_sensitivities(x0, u_steps)
        return states, chained_sensitivities(a, b, self.plant.state_shape)
