"""Embedding: how the one-step model (PDE or surrogate) enters the optimization problem."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from .backend import ProblemBuilder
from .component import Component
from .plant import Plant
from .surrogate import Surrogate


class RolloutModel(ABC):
    """A step model evaluated numerically inside every function evaluation (single shooting)."""

    @abstractmethod
    def rollout(self, x0: np.ndarray, u_steps: np.ndarray) -> np.ndarray:
        """States x_0..x_P, shaped (P+1, fields, nodes), under inputs u_steps (P, n_inputs)."""

    @abstractmethod
    def rollout_jacobian(
        self, x0: np.ndarray, u_steps: np.ndarray, states: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The states and their exact derivatives d x_k / d u_steps[j], shaped (P+1, fields, nodes, P, n_inputs).

        `states`: `rollout(x0, u_steps)` when the caller has it already (a line search evaluated the
        point), which a model may use rather than roll out again."""

    def move_jacobian(
        self, x0: np.ndarray, u_steps: np.ndarray, moves: int, states: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """As `rollout_jacobian`, but by the `moves` free moves, u_steps[k] being move min(k, moves-1):
        (P+1, fields, nodes, moves, n_inputs). By default the applied inputs' derivatives, summed over
        the steps that hold the last move; a model may compute them in these fewer directions."""
        states, jac = self.rollout_jacobian(x0, u_steps, states)
        return states, to_moves(jac, moves)


def to_moves(d_steps: np.ndarray, n_moves: int) -> np.ndarray:
    """Derivatives w.r.t. the P applied inputs (last two axes) -> w.r.t. the M free moves (held after M)."""
    d_moves = d_steps[..., :n_moves, :].copy()
    d_moves[..., n_moves - 1, :] += d_steps[..., n_moves:, :].sum(axis=-2)
    return d_moves


def chained_sensitivities(a: np.ndarray, b: np.ndarray, state_shape: tuple[int, ...]) -> np.ndarray:
    """A rollout's d x_k / d u_j, shaped (P+1, *state_shape, P, n_inputs), from every step's derivatives
    a[k] = d x_{k+1}/d x_k (P, n_states, n_states) and b[k] = d x_{k+1}/d u_k (P, n_states, n_inputs):
    d x_{k+1}/d u_j = a[k] d x_k/d u_j for j < k, and b[k] for j = k."""
    steps, n, m = b.shape
    jac = np.zeros((steps + 1, n, steps, m))
    for k in range(steps):
        jac[k + 1, :, :k] = np.einsum("ij,jpm->ipm", a[k], jac[k, :, :k])
        jac[k + 1, :, k] = b[k]
    return jac.reshape(steps + 1, *state_shape, steps, m)


class StepFormulation:
    """What `Embedding.add_step_model` wrote into one NLP, kept by the transcriber: a formulation with
    variables of its own gives their initial values, so the embedding itself stays unchanged by a build."""

    def auxiliary_values(self, x: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray]:
        """Initial values of the formulation's own variables (per step: x[k], u[k] -> x[k+1]), by name; {} if none."""
        return {}


class Embedding(Component):
    """Embeddings for direct transcription provide `step-constraints` (`add_step_model`); those that can
    drive single shooting provide `rollout-model` (`rollout_model`)."""

    #: solver options its problems solve fastest with, named as the backends' configs name them
    #: (Ipopt's `linear_solver`, `mumps_ordering`): the assembly hands them to the backend's
    #: `Config.defaults_for`, which takes those it knows, under the user's own options
    SOLVER_HINTS: ClassVar[Mapping[str, Any]] = {}

    @abstractmethod
    def add_step_model(
        self,
        builder: ProblemBuilder,
        plant: Plant,
        surrogate: Surrogate | None,
        x_next: np.ndarray,
        x: np.ndarray,
        u: np.ndarray,
    ) -> StepFormulation | None:
        """Constrain x_next[k] to follow (x[k], u[k]) for every step k; return what was built when it has
        variables of its own to initialize (None: nothing beyond the constraints).

        `x_next` and `x` are object arrays shaped (P, n_fields, n_nodes) of the builder's variables,
        `u` is shaped (P, n_inputs) (inputs already held after the control horizon).
        """

    @abstractmethod
    def predict_step(
        self, plant: Plant, surrogate: Surrogate | None, x: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        """The same step model evaluated numerically, for initial guesses and warm starts."""

    def build_record(self) -> dict[str, Any]:
        """What the last build made of the step model that `summary.json["network"]["embedding"]`
        records (a network embedding: how it smoothed a ReLU network); {} when there is nothing to say."""
        return {}

    def rollout_model(self, plant: Plant, surrogate: Surrogate | None) -> RolloutModel:
        """The step model rolled out over a horizon with its input sensitivities, for single shooting
        (embeddings that provide `rollout-model`)."""
        raise NotImplementedError(f"embedding {self.NAME!r} cannot drive single shooting")
