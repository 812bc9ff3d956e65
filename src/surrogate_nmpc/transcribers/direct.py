"""Direct transcription: states at every step and the free input moves are all decision variables.

Variables: x[0..P] (x[0] is tied to the measured state by an equality, so a measurement slightly
outside the state bounds stays feasible) and u[0..M-1]; u is held at u[M-1] after the control
horizon. Objective (paper eq. 34): sum_k sum_m L_m (y_sp,m - y_m,k)^2 + sum_k sum_l W_l du_l,k^2,
with du_0 = u_0 - u_previous.

For a backend that exploits stages (`stage-structure`, e.g. casadi-fatrop) the same problem is
written stage by stage (`StagedDirectProblem`): every stage's cost and constraints may touch only its
own variables and, for the dynamics, the next stage's states.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..interfaces.backend import SolveResult, Stages
from ..interfaces.component import ComponentConfig
from ..interfaces.transcriber import Plan, TranscribedProblem, Transcriber


class DirectConfig(ComponentConfig):
    stages: Literal["auto", "explicit", "lifted"] = Field(
        "auto",
        description="on a stage-structured backend: explicit: the step model's rows x_{k+1} - F(x_k, u_k) "
        "are the dynamics; lifted: the next state is a decision of stage k, the step model a path "
        "equality, x_{k+1} = that decision the dynamics (for implicit steps); auto: explicit where "
        "the embedding writes explicit steps (explicit-step), else lifted",
    )


def held_inputs(u, prediction_horizon: int):
    """The input applied at each of the P steps: u[k] for k < M, then u[M-1]."""
    m = u.shape[0]
    return np.stack([u[min(k, m - 1)] for k in range(prediction_horizon)])


def tracking_objective(plant, x, u, y_sp, u_previous, u_before=None):
    """Paper eq. 34 over object arrays (or numbers): x (P+1, fields, nodes), u (M, inputs); each move
    is u[k] - u_before[k], by default u_before = (u_previous, u[0], ..., u[M-2])."""
    weights_y, weights_u = plant.output_weights(), plant.input_move_weights()
    if u_before is None:
        u_before = [u_previous, *u[:-1]]
    total = 0
    for k in range(x.shape[0]):
        for m, y in enumerate(plant.outputs(x[k])):
            total = total + weights_y[m] * (y_sp[m] - y) ** 2
    for k in range(u.shape[0]):
        for j in range(u.shape[1]):
            total = total + weights_u[j] * (u[k, j] - u_before[k][j]) ** 2
    return total


def applied_input_gap(u, reference, bounds) -> float:
    """The largest difference between two first moves, as a fraction of each input's range."""
    lo, hi = (np.asarray(b, dtype=float) for b in bounds)
    return float(np.max(np.abs(np.asarray(u) - np.clip(reference, lo, hi)) / (hi - lo)))


class DirectProblem(TranscribedProblem):
    def __init__(self, plant, embedding, backend, surrogate):
        self.plant, self.embedding, self.surrogate = plant, embedding, surrogate
        self.formulation = None  # what the embedding built, if it has variables of its own
        cfg = plant.config
        self.P, self.M = cfg.prediction_horizon, cfg.control_horizon  # M <= P: PlantConfig checks it
        shape = plant.state_shape
        x_lo, x_hi = plant.state_bounds()
        self.u_bounds = plant.input_bounds()

        builder = backend.new_builder()
        lb = np.concatenate([np.full((1, *shape), -np.inf), np.broadcast_to(x_lo, (self.P, *shape))])
        ub = np.concatenate([np.full((1, *shape), np.inf), np.broadcast_to(x_hi, (self.P, *shape))])
        x = self.state_variables(builder, lb, ub)
        x0 = builder.parameter("x0", shape)
        y_sp = builder.parameter("setpoint", (plant.n_outputs,))
        u_prev = builder.parameter("u_previous", (plant.n_inputs,))
        builder.add_equalities("initial_state", (x[0] - x0).ravel())
        self.write(builder, x, y_sp, u_prev)
        self.nlp = backend.compile(builder)
        self.n_variables, self.n_constraints = self.nlp.n_variables, self.nlp.n_constraints

    def write(self, builder, x, y_sp, u_prev):
        """The inputs, the step model and the objective, on the states x[0..P]."""
        u = builder.variable("u", (self.M, self.plant.n_inputs), *self.u_bounds)
        self.add_step_model(builder, x, held_inputs(u, self.P))
        builder.set_objective(tracking_objective(self.plant, x, u, y_sp, u_prev))

    def state_variables(self, builder, lb, ub):
        """x[0..P] as decision variables, shaped (P+1, fields, nodes)."""
        return builder.variable("x", lb.shape, lb, ub)

    def add_step_model(self, builder, x, u_steps):
        self.formulation = self.embedding.add_step_model(
            builder, self.plant, self.surrogate, x[1:], x[:-1], u_steps
        )

    def initial_guess(self, x0, u_previous):
        u = np.tile(np.asarray(u_previous, dtype=float), (self.M, 1))
        xs = [np.asarray(x0, dtype=float)]
        for uk in held_inputs(u, self.P):
            xs.append(self.embedding.predict_step(self.plant, self.surrogate, xs[-1], uk))
        x = np.stack(xs)
        return Plan(u=u, x=x, extra=self._auxiliary(x, u))

    def _auxiliary(self, x, u):
        if self.formulation is None:
            return {}
        return self.formulation.auxiliary_values(x[:-1], held_inputs(u, self.P))

    #: blocks of the solution that are not the plan's (they follow from it at every start)
    DERIVED: tuple[str, ...] = ()

    def initial(self, guess, x0, u_previous):
        """The solver's starting point by block name, from a plan."""
        initial = {"x": guess.x.copy(), "u": guess.u}
        initial["x"][0] = x0
        return initial

    def solve(self, x0, setpoint, u_previous, guess):
        result: SolveResult = self.nlp.solve(
            {"x0": x0, "setpoint": setpoint, "u_previous": u_previous},
            {**guess.extra, **self.initial(guess, x0, u_previous)},
        )
        u = np.clip(result.values["u"][: self.M], *self.u_bounds)
        if result.full_solve is not None:
            result.full_solve_gap = applied_input_gap(u[0], result.full_solve["u"][0], self.u_bounds)
        extra = {k: v for k, v in result.values.items() if k not in ("x", "u", *self.DERIVED)}
        return result, Plan(u=u, x=result.values["x"], extra=extra)

    def shift(self, plan):
        x = np.concatenate([plan.x[1:], plan.x[-1:]])
        u = np.concatenate([plan.u[1:], plan.u[-1:]])
        extra = {k: np.concatenate([v[1:], v[-1:]]) for k, v in plan.extra.items()}
        extra.update(self._auxiliary(x, u))  # a forward pass at the shifted plan, where the embedding has one
        return Plan(u=u, x=x, extra=extra)

    def solver_info(self):
        return self.nlp.solver_info()

    def log_into(self, folder):
        if hasattr(self.nlp, "log_into"):  # a plugin's NLP need not derive from CompiledNLP
            self.nlp.log_into(folder)


class StagedDirectProblem(DirectProblem):
    """The direct transcription stage by stage, for a stage-structured solver. Stage k's states are
    x_k and the input applied before it, u_last_k (so a move u_k - u_last_k is the stage's own cost);
    its controls are the applied input u_k and, lifted, the next state x_next_k; the step model's
    auxiliary variables join the stage whose rows use them. An input is held after the control
    horizon by u_k = u_last_k, a path equality, rather than by sharing one variable across stages."""

    DERIVED = ("u_last", "x_next")

    def __init__(self, plant, embedding, backend, surrogate, lifted: bool):
        self.lifted = lifted
        super().__init__(plant, embedding, backend, surrogate)

    def write(self, builder, x, y_sp, u_prev):
        plant, P, M = self.plant, self.P, self.M
        n_u = plant.n_inputs
        u = builder.variable("u", (P, n_u), *self.u_bounds)
        u_last = builder.variable("u_last", (P + 1, n_u))
        builder.add_equalities("input_before", u_last[0] - u_prev)
        builder.add_equalities("input_carried", (u_last[1:] - u).ravel())
        if P > M:
            builder.add_equalities("input_held", (u[M:] - u_last[M:P]).ravel())
        if self.lifted:
            lb, ub = plant.state_bounds()
            shape = (P, *plant.state_shape)
            x_next = builder.variable("x_next", shape, np.broadcast_to(lb, shape), np.broadcast_to(ub, shape))
            builder.add_equalities("next_state", (x[1:] - x_next).ravel())
            self.formulation = self.embedding.add_step_model(
                builder, plant, self.surrogate, x_next, x[:-1], u
            )
        else:
            self.add_step_model(builder, x, u)
            x_next = np.empty((P, 0), dtype=object)
        builder.set_objective(tracking_objective(plant, x, u[:M], y_sp, u_prev, u_before=u_last[:M]))
        none = np.empty(0, dtype=object)
        builder.declare_stages(
            Stages(
                states=[np.concatenate([x[k].ravel(), u_last[k]]) for k in range(P + 1)],
                controls=[np.concatenate([u[k], x_next[k].ravel()]) for k in range(P)] + [none],
            )
        )

    def initial(self, guess, x0, u_previous):
        initial = super().initial(guess, x0, u_previous)
        u = held_inputs(guess.u, self.P)
        initial["u"] = u
        initial["u_last"] = np.vstack([u_previous, u])
        if self.lifted:
            initial["x_next"] = initial["x"][1:]
        return initial


class DirectTranscriber(Transcriber):
    NAME = "direct"
    DESCRIPTION = "direct transcription: all states and free inputs over the horizon are NLP variables"
    Config = DirectConfig
    PROVIDES = frozenset({"direct-transcription"})
    REQUIRES = frozenset({"algebraic-nlp", "step-constraints"})

    config: DirectConfig

    def build(self, plant, embedding, backend, surrogate=None):
        if not backend.takes_stages():
            return DirectProblem(plant, embedding, backend, surrogate)
        form = self.config.stages
        if form == "auto":
            form = "explicit" if "explicit-step" in embedding.PROVIDES else "lifted"
        return StagedDirectProblem(plant, embedding, backend, surrogate, lifted=form == "lifted")
