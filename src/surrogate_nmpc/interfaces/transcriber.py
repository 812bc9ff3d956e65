"""Transcriber: turns the optimal control problem of a plant into something a backend solves."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .backend import NLPBackend, SolveResult
from .component import Component
from .embedding import Embedding
from .plant import Plant
from .surrogate import Surrogate


@dataclass
class Plan:
    """A solution (or guess) over the horizon: inputs (M, n_inputs), predicted states (P+1, fields, nodes)."""

    u: np.ndarray
    x: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)


class TranscribedProblem(ABC):
    """One controller's problem, built once and solved at every closed-loop step."""

    n_variables: int
    n_constraints: int

    @abstractmethod
    def initial_guess(self, x0: np.ndarray, u_previous: np.ndarray) -> Plan:
        """A feasible path under constant input u_previous, simulated with the step model."""

    @abstractmethod
    def solve(
        self, x0: np.ndarray, setpoint: np.ndarray, u_previous: np.ndarray, guess: Plan
    ) -> tuple[SolveResult, Plan]: ...

    @abstractmethod
    def shift(self, plan: Plan) -> Plan:
        """The plan moved one step forward: the warm start of the next solve."""

    def solver_info(self) -> dict[str, Any]:
        return {}

    def log_into(self, folder: Path) -> None:  # noqa: B027  (a hook: most solvers write no log file)
        """The run's folder, for the solver's own log file (`CompiledNLP.log_into`)."""


class Transcriber(Component):
    """Writes a plant's optimal control problem, with an embedding's step model, for a backend."""

    @abstractmethod
    def build(
        self, plant: Plant, embedding: Embedding, backend: NLPBackend, surrogate: Surrogate | None = None
    ) -> TranscribedProblem:
        """The plant's optimal control problem over its horizon, its step model written by `embedding`
        (from `surrogate` where it uses one), compiled by `backend`: built once, solved every step."""
