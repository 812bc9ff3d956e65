"""Single shooting: only the M free input moves are decision variables; the model is rolled out
inside every objective and constraint evaluation (the paper's point of comparison).

Objective: paper eq. 34 on the rolled-out outputs. State bounds over the horizon become
inequality constraints. Derivatives are either left to the solver (`finite-difference`, the
paper's way) or exact (`exact`): the embedding's rollout model gives d x_k / d u, and the chain
rule below turns it into the objective gradient and the constraint Jacobian.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Literal

import numpy as np
from pydantic import Field

from ..interfaces.backend import ShootingNLP
from ..interfaces.component import ComponentConfig
from ..interfaces.transcriber import Plan, TranscribedProblem, Transcriber
from .direct import held_inputs, tracking_objective


class ShootingConfig(ComponentConfig):
    derivatives: Literal["exact", "finite-difference"] = Field(
        "exact",
        description="exact: rollout sensitivities / autograd; finite-difference: the solver's own estimate",
    )


class ShootingProblem(TranscribedProblem):
    """`gauss_newton`: the NLP carries the objective's Gauss–Newton Hessian; `ranged`: a state with
    bounds is one constraint row x_lo <= x <= x_hi (solvers that take ranges, Ipopt), not one row per
    bound as c(v) >= 0 (SLSQP)."""

    def __init__(
        self, plant, embedding, backend, surrogate, config: ShootingConfig, gauss_newton=False, ranged=False
    ):
        self.plant, self.embedding, self.surrogate, self.backend = plant, embedding, surrogate, backend
        self.gauss_newton, self.ranged = gauss_newton, ranged
        self.exact = config.derivatives == "exact"
        cfg = plant.config
        self.P, self.M = cfg.prediction_horizon, cfg.control_horizon  # M <= P: PlantConfig checks it
        self.rollout = embedding.rollout_model(plant, surrogate)
        self.u_lo, self.u_hi = plant.input_bounds()
        x_lo, x_hi = plant.state_bounds()
        self.x_lo = np.broadcast_to(x_lo, (self.P, *plant.state_shape)).ravel()
        self.x_hi = np.broadcast_to(x_hi, (self.P, *plant.state_shape)).ravel()
        self.lower_rows, self.upper_rows = np.isfinite(self.x_lo), np.isfinite(self.x_hi)
        self.bounded_rows = self.lower_rows | self.upper_rows
        self.n_variables = self.M * plant.n_inputs
        if ranged:
            self.n_constraints = int(self.bounded_rows.sum())
        else:
            self.n_constraints = int(self.lower_rows.sum() + self.upper_rows.sum())
        # the move penalty's Hessian: sum_k W (u_k - u_{k-1})^2 over v = (u_0, ..., u_{M-1}) flat
        moves = np.eye(self.M) - np.eye(self.M, k=-1)  # row k: u_k - u_{k-1} (u_{-1} fixed)
        self.moves_hessian = 2 * np.kron(moves.T @ moves, np.diag(plant.input_move_weights()))

    def _moves(self, v):
        return v.reshape(self.M, self.plant.n_inputs)

    def initial_guess(self, x0, u_previous):
        u = np.tile(np.asarray(u_previous, dtype=float), (self.M, 1))
        return Plan(u=u, x=self.rollout.rollout(x0, held_inputs(u, self.P)))

    def _nlp(self, x0, setpoint, u_previous) -> ShootingNLP:
        plant = self.plant
        weights_y, weights_u = plant.output_weights(), plant.input_move_weights()
        out_f = np.array([f for f, _ in plant.OUTPUT_NODES])
        out_v = np.array([v for _, v in plant.OUTPUT_NODES])
        # rollouts by the exact bytes of v, the most recent last: SLSQP asks for the objective and the
        # constraints at the same points, and its finite differences of the two step to the same
        # n_variables points, so one rollout serves both (the +2: the base point and a line-search point)
        cache: OrderedDict[bytes, dict] = OrderedDict()
        cache_size = self.n_variables + 2

        def evaluate(v, derivatives=False):
            """(states, d states / d moves) at v; the derivatives only when asked (line searches need none)."""
            key = v.tobytes()
            entry = cache.get(key)
            if entry is None:
                entry = cache[key] = {"steps": held_inputs(self._moves(v), self.P)}
                if len(cache) > cache_size:
                    cache.popitem(last=False)
            cache.move_to_end(key)
            if derivatives and "jac" not in entry:
                x, jac = self.rollout.move_jacobian(x0, entry["steps"], self.M, entry.get("x"))
                entry.setdefault("x", x)  # a value already given at v stays the one given
                entry["jac"] = jac
            if "x" not in entry:
                entry["x"] = self.rollout.rollout(x0, entry["steps"])
            return entry["x"], entry.get("jac")

        def objective(v):
            x, _ = evaluate(v)
            return float(tracking_objective(plant, x, self._moves(v), setpoint, u_previous))

        def constraints(v):
            x = evaluate(v)[0][1:].ravel()
            if self.ranged:
                return x[self.bounded_rows]
            return np.concatenate([(x - self.x_lo)[self.lower_rows], (self.x_hi - x)[self.upper_rows]])

        def gradient(v):
            x, jac = evaluate(v, derivatives=True)
            u = self._moves(v)
            residual = x[:, out_f, out_v] - setpoint  # (P+1, n_outputs)
            d_outputs = jac[:, out_f, out_v]  # (P+1, n_outputs, M, n_inputs)
            grad = np.einsum("km,kmpj->pj", 2 * weights_y * residual, d_outputs)
            moves = np.diff(np.vstack([u_previous, u]), axis=0) * 2 * weights_u  # (M, n_inputs)
            grad += moves
            grad[:-1] -= moves[1:]
            return grad.ravel()

        def constraints_jacobian(v):
            jac = evaluate(v, derivatives=True)[1][1:].reshape(self.P * plant.n_states, -1)
            if self.ranged:
                return jac[self.bounded_rows]
            return np.vstack([jac[self.lower_rows], -jac[self.upper_rows]])

        def gauss_newton(v, factor, multipliers):
            """The objective's Gauss–Newton Hessian: its outputs' first derivatives only (exact for the
            moves); the state bounds' curvature and the model's second derivatives are left out."""
            d_outputs = evaluate(v, derivatives=True)[1][:, out_f, out_v].reshape(-1, self.n_variables)
            weights = np.tile(weights_y, len(d_outputs) // len(weights_y))
            return factor * (2 * d_outputs.T @ (weights[:, None] * d_outputs) + self.moves_hessian)

        return ShootingNLP(
            objective=objective,
            constraints=constraints,
            lower=np.tile(self.u_lo, self.M),
            upper=np.tile(self.u_hi, self.M),
            gradient=gradient if self.exact else None,
            constraints_jacobian=constraints_jacobian if self.exact else None,
            hessian=gauss_newton if self.gauss_newton else None,
            constraints_lower=self.x_lo[self.bounded_rows] if self.ranged else None,
            constraints_upper=self.x_hi[self.bounded_rows] if self.ranged else None,
        )

    def solve(self, x0, setpoint, u_previous, guess):
        nlp = self._nlp(
            np.asarray(x0, dtype=float),
            np.asarray(setpoint, dtype=float),
            np.asarray(u_previous, dtype=float),
        )
        v0 = np.clip(guess.u.ravel(), nlp.lower, nlp.upper)
        result = self.backend.minimize(nlp, v0)
        u = np.clip(self._moves(result.values["v"]), self.u_lo, self.u_hi)
        x = self.rollout.rollout(x0, held_inputs(u, self.P))
        result.values = {"u": u, "x": x}
        return result, Plan(u=u, x=x)

    def shift(self, plan):
        u = np.concatenate([plan.u[1:], plan.u[-1:]])
        return Plan(u=u, x=None if plan.x is None else np.concatenate([plan.x[1:], plan.x[-1:]]))


class ShootingTranscriber(Transcriber):
    NAME = "shooting"
    DESCRIPTION = (
        "single shooting: the free input moves are the only variables; the model is rolled out per evaluation"
    )
    Config = ShootingConfig
    PROVIDES = frozenset({"shooting", "rollout-transcription"})
    REQUIRES = frozenset({"shooting-solver", "rollout-model"})

    def build(self, plant, embedding, backend, surrogate=None):
        return ShootingProblem(plant, embedding, backend, surrogate, self.config)
