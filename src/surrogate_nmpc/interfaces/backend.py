"""NLPBackend: the modelling layer that holds the transcribed problem and the solver that solves it.

Transcribers and embeddings write the problem against `ProblemBuilder` with numpy object arrays of
the backend's scalar expressions, so one transcription serves every algebraic backend; the backend
then compiles the problem once per controller and solves it at every step with new parameters.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..physics.ops import ArrayOps
from ..status import SolveStatus  # noqa: F401  (part of this interface: SolveResult.status)
from .component import Component


@dataclass
class SolveResult:
    status: SolveStatus
    values: dict[str, np.ndarray]
    objective: float
    iterations: int | None  # None where the solver reported no count
    solve_time_s: float
    message: str = ""
    qp_time_s: float | None = None  # of the solve's QPs, where the solver is a sequence of them (RTI)
    full_solve: dict[str, np.ndarray] | None = None  # the converged solve's values, where asked (RTI)
    full_solve_gap: float | None = None  # the transcriber's measure of the difference to `full_solve`


class ExternalEquations(ABC):
    """Equations r(y) = 0 evaluated outside the modelling layer (e.g. a network in torch), with exact
    derivatives in fixed sparsity patterns: the Jacobian in COO form, the Hessian of lambda . r as
    its lower triangle (row >= col). Backends that provide `external-functions` accept them through
    `ProblemBuilder.add_external_equations`."""

    n_inputs: int
    n_equations: int

    @abstractmethod
    def residuals(self, y: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def jacobian_structure(self) -> tuple[np.ndarray, np.ndarray]: ...

    @abstractmethod
    def jacobian(self, y: np.ndarray) -> np.ndarray:
        """Values in the order of `jacobian_structure`."""

    @abstractmethod
    def hessian_structure(self) -> tuple[np.ndarray, np.ndarray]: ...

    @abstractmethod
    def hessian(self, y: np.ndarray, multipliers: np.ndarray) -> np.ndarray:
        """Values of the lower triangle of d^2 (multipliers . r) / dy^2, in the order of `hessian_structure`."""


@dataclass
class Stages:
    """An optimal control problem's stages k = 0..N as its transcriber wrote them: the entries (of the
    builder's variables) of each stage's states and of its controls, the last stage's controls empty.
    A stage-structured solver orders the variables by stage from it and reads each constraint's stage
    from the variables it touches: one that reaches stage k+1's states is stage k's dynamics."""

    states: list[np.ndarray]
    controls: list[np.ndarray]


class ProblemBuilder(ABC):
    """Collects variables, parameters, constraints and the objective of one NLP.

    Beyond the abstract methods a builder may take more, and says so in `PROVIDES`, capability tags
    of the backends' vocabulary (each also among its backend's `PROVIDES`, so that checking a
    combination already knows them): `matrix-equations` (`add_matrix_equations`), `pyomo`
    (`model`, `register_variable`) and `stage-structure` (`declare_stages`). Embeddings ask `PROVIDES`; the methods of a capability the
    builder does not provide refuse in one line."""

    #: the optional capabilities this builder has (see the class docstring)
    PROVIDES: ClassVar[frozenset[str]] = frozenset()

    ops: ArrayOps

    @abstractmethod
    def variable(self, name: str, shape: tuple[int, ...], lb: Any = None, ub: Any = None) -> np.ndarray:
        """A block of decision variables as an object array; bounds broadcast to `shape` (None = free)."""

    @abstractmethod
    def parameter(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A block of parameters, set anew at every solve without rebuilding the problem."""

    @abstractmethod
    def add_equalities(self, name: str, residuals: np.ndarray) -> None:
        """Constrain every entry of `residuals` to zero."""

    def add_step_equalities(self, name: str, residual: Callable[..., Any], *per_step: np.ndarray) -> None:
        """Constrain residual(a[k], b[k], ...) = 0 for every step k (the leading axis of each array).

        The default loops; backends override it to trace `residual` once and reuse it for all steps.
        """
        for k in range(per_step[0].shape[0]):
            self.add_equalities(f"{name}[{k}]", np.asarray(residual(*(a[k] for a in per_step)), dtype=object))

    @abstractmethod
    def set_objective(self, expression: Any) -> None: ...

    def add_external_equations(self, name: str, equations: ExternalEquations, inputs: np.ndarray) -> None:
        """Constrain equations(inputs) = 0, where `inputs` are entries of this builder's variables."""
        raise NotImplementedError(f"{type(self).__name__} takes no external equations")

    def add_matrix_equations(self, name: str, residual: Callable[..., Any], *inputs: np.ndarray) -> None:
        """residual(*matrices) = 0 written in the layer's matrix algebra, each input (a 1-D or 2-D array
        of variable entries) handed over as one matrix (`matrix-equations`)."""
        raise NotImplementedError(f"{type(self).__name__} takes no matrix equations (no 'matrix-equations')")

    def declare_stages(self, stages: Stages) -> None:
        """The problem's stages, for a solver that exploits them (`stage-structure`)."""
        raise NotImplementedError(f"{type(self).__name__} takes no stages (no 'stage-structure')")

    @property
    def model(self) -> Any:
        """The Pyomo model the problem is written on, for components that add Pyomo blocks (`pyomo`)."""
        raise NotImplementedError(f"{type(self).__name__} holds no Pyomo model (no 'pyomo')")

    def register_variable(self, name: str, entries: np.ndarray) -> np.ndarray:
        """Make variables created on `model` by other means (OMLT blocks, pyomo.dae states) a named
        block of the solution, and return them (`pyomo`)."""
        raise NotImplementedError(f"{type(self).__name__} registers no outside variables (no 'pyomo')")


class CompiledNLP(ABC):
    """A problem compiled once; `solve` only sets parameters and the initial point."""

    n_variables: int
    n_constraints: int

    @abstractmethod
    def solve(self, parameters: dict[str, np.ndarray], initial: dict[str, np.ndarray]) -> SolveResult: ...

    def solver_info(self) -> dict[str, Any]:
        """Solver name, version and options, recorded in the run summary."""
        return {}

    def set_ipopt_config(self, config: Any) -> None:
        """Solve with these options (the backend's `Config`) from now on, the compiled problem kept: a
        benchmark compares linear solvers on one build. Ipopt NLPs take it; others refuse."""
        raise NotImplementedError(f"{type(self).__name__} takes no other solver options after its build")

    def log_into(self, folder: Path) -> None:  # noqa: B027  (a hook: most solvers write no log file)
        """The run's folder, where the solver writes its own log file if its options ask for one
        (under a name the backend chooses, never one from the options); by default it writes none."""


class NLPBackend(Component):
    """Base of every backend; subclass `AlgebraicNLPBackend` or `ShootingBackend`.

    A backend's constructor only keeps its options: what its solver refuses of them is found by
    `preflight`, which the assembly calls once the components exist, before anything is built."""

    #: True where a solve is by design one iterate, not a converged optimum (real-time iterations):
    #: agreement checks then hold its closed loop to another step model's tolerance
    REAL_TIME_ITERATES: ClassVar[bool] = False

    def preflight(self) -> None:  # noqa: B027  (a hook: most backends have nothing to ask their solver)
        """Refuse in one line (`ConfigError`) options the solver will not take, before a build; by
        default there is nothing to check. Runs at most one solve per set of options and process."""

    def solver_info(self) -> dict[str, Any]:
        """Solver name, version and options, recorded in the run summary where the transcribed
        problem gives none (a shooting problem: its backend holds the solver)."""
        return {}


class AlgebraicNLPBackend(NLPBackend):
    """A modelling layer that holds the whole transcribed problem and an NLP solver for it."""

    PROVIDES = frozenset({"algebraic-nlp"})

    @abstractmethod
    def new_builder(self) -> ProblemBuilder: ...

    @abstractmethod
    def compile(self, builder: ProblemBuilder) -> CompiledNLP: ...

    def takes_stages(self) -> bool:
        """Whether the transcriber should write the problem stage by stage for this backend's builder
        (`declare_stages`): by default where the backend provides `stage-structure`; a backend whose
        options choose its solver (casadi-rti's `qpsol`) says so per instance."""
        return "stage-structure" in self.PROVIDES


@dataclass
class ShootingNLP:
    """A problem in the free inputs only: objective and inequality constraints c(v) >= 0 of a flat vector v.

    `gradient` and `constraints_jacobian` are None when the solver should estimate them itself;
    `hessian(v, objective_factor, multipliers)`, where given, is the Lagrangian's Hessian or an
    approximation of it (n, n) for solvers that take one (Ipopt), else None. With
    `constraints_lower` and `constraints_upper` the rows are ranges, lower <= c(v) <= upper (for
    solvers that take them), instead of c(v) >= 0.
    """

    objective: Callable[[np.ndarray], float]
    constraints: Callable[[np.ndarray], np.ndarray]
    lower: np.ndarray
    upper: np.ndarray
    gradient: Callable[[np.ndarray], np.ndarray] | None = None
    constraints_jacobian: Callable[[np.ndarray], np.ndarray] | None = None
    hessian: Callable[[np.ndarray, float, np.ndarray], np.ndarray] | None = None
    constraints_lower: np.ndarray | None = None
    constraints_upper: np.ndarray | None = None


class ShootingBackend(NLPBackend):
    """A solver for problems whose model is rolled out inside every function evaluation."""

    PROVIDES = frozenset({"shooting-solver"})

    @abstractmethod
    def minimize(self, problem: ShootingNLP, initial: np.ndarray) -> SolveResult:
        """Minimize from `initial`; `values["v"]` of the result holds the solution vector."""
