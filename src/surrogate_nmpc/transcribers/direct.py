"""Direct transcription: states at every step and the free input moves are all decision variables.

Variables: x[0..P] (x[0] is tied to the measured state by an equality, so a measurement slightly
outside the state bounds stays feasible) and u[0..M-1]; u is held at u[M-1] after the control
horizon. Objective (paper eq. 34): sum_k sum_m L_m (y_sp,m - y_m,k)^2 + sum_k sum_l W_l du_l,k^2,
with du_0 = u_0 - u_previous.
"""

from __future__ import annotations

import numpy as np

from ..interfaces.backend import SolveResult
from ..interfaces.transcriber import Plan, TranscribedProblem, Transcriber


def held_inputs(u, prediction_horizon: int):
    """The input applied at each of the P steps: u[k] for k < M, then u[M-1]."""
    m = u.shape[0]
    return np.stack([u[min(k, m - 1)] for k in range(prediction_horizon)])


def tracking_objective(plant, x, u, y_sp, u_previous):
    """Paper eq. 34 over object arrays (or numbers): x (P+1, fields, nodes), u (M, inputs)."""
    weights_y, weights_u = plant.output_weights(), plant.input_move_weights()
    total = 0
    for k in range(x.shape[0]):
        for m, y in enumerate(plant.outputs(x[k])):
            total = total + weights_y[m] * (y_sp[m] - y) ** 2
    previous = u_previous
    for k in range(u.shape[0]):
        for j in range(u.shape[1]):
            total = total + weights_u[j] * (u[k, j] - previous[j]) ** 2
        previous = u[k]
    return total


class DirectProblem(TranscribedProblem):
    def __init__(self, plant, embedding, backend, surrogate):
        self.plant, self.embedding, self.surrogate = plant, embedding, surrogate
        self.formulation = None  # what the embedding built, if it has variables of its own
        cfg = plant.config
        self.P, self.M = cfg.prediction_horizon, cfg.control_horizon  # M <= P: PlantConfig checks it
        shape = plant.state_shape
        x_lo, x_hi = plant.state_bounds()
        u_lo, u_hi = plant.input_bounds()
        self.u_bounds = (u_lo, u_hi)

        builder = backend.new_builder()
        lb = np.concatenate([np.full((1, *shape), -np.inf), np.broadcast_to(x_lo, (self.P, *shape))])
        ub = np.concatenate([np.full((1, *shape), np.inf), np.broadcast_to(x_hi, (self.P, *shape))])
        x = self.state_variables(builder, lb, ub)
        u = builder.variable("u", (self.M, plant.n_inputs), u_lo, u_hi)
        x0 = builder.parameter("x0", shape)
        y_sp = builder.parameter("setpoint", (plant.n_outputs,))
        u_prev = builder.parameter("u_previous", (plant.n_inputs,))

        builder.add_equalities("initial_state", (x[0] - x0).ravel())
        self.add_step_model(builder, x, held_inputs(u, self.P))
        builder.set_objective(tracking_objective(plant, x, u, y_sp, u_prev))
        self.nlp = backend.compile(builder)
        self.n_variables, self.n_constraints = self.nlp.n_variables, self.nlp.n_constraints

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

    def solve(self, x0, setpoint, u_previous, guess):
        initial = {"x": guess.x.copy(), "u": guess.u}
        initial["x"][0] = x0
        result: SolveResult = self.nlp.solve(
            {"x0": x0, "setpoint": setpoint, "u_previous": u_previous}, {**guess.extra, **initial}
        )
        u = np.clip(result.values["u"], *self.u_bounds)
        extra = {k: v for k, v in result.values.items() if k not in ("x", "u")}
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


class DirectTranscriber(Transcriber):
    NAME = "direct"
    DESCRIPTION = "direct transcription: all states and free inputs over the horizon are NLP variables"
    PROVIDES = frozenset({"direct-transcription"})
    REQUIRES = frozenset({"algebraic-nlp", "step-constraints"})

    def build(self, plant, embedding, backend, surrogate=None):
        return DirectProblem(plant, embedding, backend, surrogate)
