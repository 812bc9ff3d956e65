"""CasADi modelling with the Ipopt plugin that ships inside the casadi wheel.

The problem is held as SX expressions: every step of a step model is traced once into a CasADi
Function and called per step, and `nlpsol` derives exact sparse Jacobians and Hessians.

Matrix equations (`CasadiBuilder.add_matrix_equations`, e.g. a network layer by layer with the steps
as columns) stay MX: an MX Function called on SX arguments would be inlined as scalar SX and lose
its matrix nodes. When any are present the NLP handed to `nlpsol` is built from MX symbols instead:
the SX part becomes one Function called on them, the matrix equations are MX expressions of slices
of x, and external callbacks sit beside them (`casadi_external.external_nlp_functions`). Without
them the SX-only NLP is built as before.
"""

from __future__ import annotations

import functools
import re
import time
from typing import Any, ClassVar

import numpy as np

from ..interfaces.backend import AlgebraicNLPBackend, CompiledNLP, ProblemBuilder, SolveResult
from ..interfaces.component import modules_available
from ..numerics.blocks import BlockLayout
from ..physics.ops import ops_named
from ..status import ipopt_status
from .casadi_condensed import CondensedSolving
from .ipopt_options import IpoptConfig, IpoptLog, captured_stdout, check_ipopt_options, reported_iterations
from .option_passthrough import NO_OPTIONS_FILE


def _bounds(value, shape, default):
    out = np.full(shape, default, dtype=float)
    if value is not None:
        out[...] = np.asarray(value, dtype=float)
    return out


@functools.cache
def bundled_ipopt_version() -> str:
    """The version of the Ipopt inside the casadi wheel, read from its banner on a one-variable problem."""
    import casadi as ca

    x = ca.SX.sym("x")
    solver = ca.nlpsol(
        "probe",
        "ipopt",
        {"x": x, "f": x**2},
        {"ipopt": {"print_level": 5, **NO_OPTIONS_FILE}, "print_time": False},
    )
    with captured_stdout() as capture:
        solver(x0=1.0)
    match = re.search(r"Ipopt version ([\d.]+)", capture.text)
    return match.group(1) if match else "unknown"


def probe_casadi_ipopt(options: dict) -> str | None:
    """What the casadi wheel's Ipopt says of `options` on a one-variable problem (None: it takes them)."""
    import casadi as ca

    x = ca.SX.sym("x")
    options = {**options, "print_level": 0, "sb": "yes", **NO_OPTIONS_FILE}
    try:
        solver = ca.nlpsol(
            "options_probe", "ipopt", {"x": x, "f": (x - 1) ** 2}, {"ipopt": options, "print_time": False}
        )
    except RuntimeError as exc:  # an unknown option or a value of the wrong type
        return str(exc).strip().splitlines()[-1].split(": ", 1)[-1]
    solver(x0=0.0)
    status = solver.stats().get("return_status")
    return status if status == "Invalid_Option" else None


class CasadiBuilder(ProblemBuilder):
    PROVIDES = frozenset({"matrix-equations"})

    def __init__(self):
        import casadi

        self.casadi = casadi
        self.ops = ops_named("casadi")
        self.variables: dict[str, dict] = {}
        self.parameters: dict[str, dict] = {}
        self.constraints: list = []
        self.externals: list = []  # (name, equations, input entries)
        self.matrix_equations: list = []  # (name, residual of MX matrices, input entry arrays)
        self.objective = None

    def _symbols(self, name, shape):
        n = int(np.prod(shape))
        sym = self.casadi.SX.sym(name, n)
        arr = np.empty(n, dtype=object)
        arr[:] = self.casadi.vertsplit(sym) if n else []
        return sym, arr.reshape(shape)

    def variable(self, name, shape, lb=None, ub=None):
        sym, arr = self._symbols(name, shape)
        self.variables[name] = {
            "sym": sym,
            "shape": shape,
            "lb": _bounds(lb, shape, -np.inf),
            "ub": _bounds(ub, shape, np.inf),
        }
        return arr

    def parameter(self, name, shape):
        sym, arr = self._symbols(name, shape)
        self.parameters[name] = {"sym": sym, "shape": shape}
        return arr

    def add_equalities(self, name, residuals):
        self.constraints.append(self.casadi.vertcat(*np.asarray(residuals, dtype=object).ravel()))

    def add_step_equalities(self, name, residual, *per_step):
        ca = self.casadi
        step_shapes = [a.shape[1:] for a in per_step]
        args = [self._symbols(f"{name}_arg{i}", s) for i, s in enumerate(step_shapes)]
        out = ca.vertcat(*np.asarray(residual(*(arr for _, arr in args)), dtype=object).ravel())
        fn = ca.Function(name, [sym for sym, _ in args], [out])
        for k in range(per_step[0].shape[0]):
            self.constraints.append(fn(*(ca.vertcat(*a[k].ravel()) for a in per_step)))

    def set_objective(self, expression):
        self.objective = expression

    def add_external_equations(self, name, equations, inputs):
        self.externals.append((name, equations, np.asarray(inputs, dtype=object).ravel()))

    def add_matrix_equations(self, name, residual, *inputs):
        """In CasADi MX: each input is one MX matrix of its shape (a 1-D one as a column), and every
        entry of the MX residual returned is an equality. Derivatives come from CasADi's AD on the
        matrix graph (matrix products), not from a scalar expansion."""
        arrays = [np.atleast_1d(np.asarray(a, dtype=object)) for a in inputs]
        self.matrix_equations.append((name, residual, arrays))


def _matrix_part(ca, residual, indices):
    """The residual of one matrix equation as a function of the MX vector x: each input's matrix
    gathered from x by its entries' positions (column-major, as CasADi stores it)."""

    def part(w):
        matrices = []
        for index in indices:
            rows, cols = index.shape[0], (index.shape[1] if index.ndim == 2 else 1)
            matrices.append(ca.reshape(w[index.reshape(rows, cols).T.ravel().tolist()], rows, cols))
        return ca.vec(residual(*matrices))

    return part


class NlpsolIpopt(IpoptLog):
    """An NLP solved by the Ipopt inside the casadi wheel through `nlpsol`: what casadi-ipopt and
    pyomo-casadi share once each has made its `_nlp` and the `_derivative_options` that go with it."""

    SOLVER: ClassVar[str]  # the solver in words, for the run summary
    casadi: Any
    _nlp: dict
    _derivative_options: dict

    def set_ipopt_config(self, config: IpoptConfig) -> None:
        """Solve with these Ipopt options from now on, the problem kept (a benchmark compares
        linear solvers on one build): CasADi fixes the options when it makes the solver."""
        self.config = config
        options = {"ipopt": self.ipopt_options(), "print_time": False, **self._derivative_options}
        self.solver = self.casadi.nlpsol("solver", "ipopt", self._nlp, options)

    def solver_info(self) -> dict[str, Any]:
        return {
            "solver": self.SOLVER,
            "casadi_version": self.casadi.__version__,
            "ipopt_version": bundled_ipopt_version(),
            "ipopt_options": self.ipopt_options(),
            "linear_solver": self.config.linear_solver_used(),
        }


class CasadiProblem:
    """A builder's problem as `nlpsol` takes it (`nlp_and_derivatives`), the bounds, and where each
    named block lies in x and p."""

    def __init__(self, builder: CasadiBuilder):
        ca = self.casadi = builder.casadi
        self.variables = BlockLayout({name: v["shape"] for name, v in builder.variables.items()})
        self.parameters = BlockLayout({name: v["shape"] for name, v in builder.parameters.items()})
        self.w = ca.vertcat(*(v["sym"] for v in builder.variables.values()))
        self.p = ca.vertcat(*(v["sym"] for v in builder.parameters.values()))
        self.f, self.g = builder.objective, ca.vertcat(*builder.constraints)
        self.lbx = np.concatenate([v["lb"].ravel() for v in builder.variables.values()])
        self.ubx = np.concatenate([v["ub"].ravel() for v in builder.variables.values()])
        self.position = {e.element_hash(): i for i, e in enumerate(ca.vertsplit(self.w))}
        self.n_variables = int(self.w.numel())
        self.matrices = [
            _matrix_part(ca, residual, [self.columns(a) for a in arrays])
            for _, residual, arrays in builder.matrix_equations
        ]
        self.externals = builder.externals
        self.n_constraints = 0  # known once the NLP is made
        self.callbacks: list = []  # CasADi holds no Python references to them

    def nlp_and_derivatives(self) -> tuple[dict, dict]:
        """The NLP dict and the nlpsol options that hand over its derivative Functions (none for a
        purely algebraic NLP): CasADi's exact derivatives of the SX part and of the matrix equations
        joined with the external equations' own (`casadi_external`)."""
        ca = self.casadi
        nlp = {"x": self.w, "p": self.p, "f": self.f, "g": self.g}
        self.n_constraints = int(self.g.numel())
        if not (self.externals or self.matrices):
            return nlp, {}
        from .casadi_external import external_nlp_functions, make_callbacks

        externals = [
            (eq, make_callbacks(eq, name, self.columns(entries), self.n_variables))
            for name, eq, entries in self.externals
        ]
        self.callbacks = [cb for _, cbs in externals for cb in cbs]
        nlp, options = external_nlp_functions(ca, self.w, self.p, self.f, self.g, externals, self.matrices)
        self.n_constraints = int(nlp["g"].numel())
        return nlp, options

    def differentiated_nlp(self) -> dict:
        """The NLP as one dict that CasADi differentiates itself, for a solver that takes no derivative
        Functions (fatrop): SX where it is all SX, else MX with the SX part one Function called on it
        and external equations as callbacks that say their own derivatives."""
        ca = self.casadi
        if not (self.matrices or self.externals):
            nlp = {"x": self.w, "p": self.p, "f": self.f, "g": self.g}
        else:
            from .casadi_external import differentiable_residual

            w, p = ca.MX.sym("x", self.n_variables), ca.MX.sym("p", self.p.numel())
            f, g = ca.Function("algebraic", [self.w, self.p], [self.f, self.g])(w, p)
            rows = [g, *(part(w) for part in self.matrices)]
            for name, equations, entries in self.externals:
                residual, callbacks = differentiable_residual(
                    equations, name, self.columns(entries), self.n_variables
                )
                self.callbacks.extend(callbacks)
                rows.append(residual(w))
            nlp = {"x": w, "p": p, "f": f, "g": ca.vertcat(*rows)}
        self.n_constraints = int(nlp["g"].numel())
        return nlp

    def columns(self, entries) -> np.ndarray:
        """The positions in x of variable entries (an object array of the builder's symbols)."""
        entries = np.asarray(entries, dtype=object)
        if entries.size == 0:
            return np.zeros(entries.shape, dtype=int)
        return np.vectorize(lambda e: self.position[e.element_hash()], otypes=[int])(entries)


class DifferentiatedCasadiNLP(CompiledNLP):
    """Base of the CasADi NLPs that CasADi differentiates itself (`CasadiProblem.differentiated_nlp`:
    fatrop, real-time iterations): the builder's problem, its NLP dict, blocks and sizes."""

    def __init__(self, builder: CasadiBuilder):
        import casadi as ca

        self.casadi: Any = ca
        self.problem = CasadiProblem(builder)
        self.differentiated = self.problem.differentiated_nlp()
        self._callbacks = self.problem.callbacks  # CasADi holds no Python references to them
        self.variables, self.parameters = self.problem.variables, self.problem.parameters
        self.n_variables, self.n_constraints = self.problem.n_variables, self.problem.n_constraints


class CasadiNLP(NlpsolIpopt, CompiledNLP):
    SOLVER = "ipopt (casadi nlpsol)"

    def __init__(self, builder: CasadiBuilder, config: IpoptConfig):
        self.casadi, self.config = builder.casadi, config
        problem = CasadiProblem(builder)
        self.variables, self.parameters = problem.variables, problem.parameters
        self.lbx, self.ubx = problem.lbx, problem.ubx
        self._nlp, self._derivative_options = problem.nlp_and_derivatives()
        self.n_variables, self.n_constraints = problem.n_variables, problem.n_constraints
        self._callbacks = problem.callbacks
        self.set_ipopt_config(config)

    def solve(self, parameters, initial):
        x0 = np.clip(self.variables.pack(initial), self.lbx, self.ubx)
        p = self.parameters.pack(parameters)
        start = time.perf_counter()
        sol = self.solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        status_name = stats.get("return_status", "unknown")
        status = ipopt_status(status_name)
        values = self.variables.unpack(np.asarray(sol["x"]).ravel())
        return SolveResult(
            status=status,
            values=values,
            objective=float(sol["f"]),
            iterations=reported_iterations(status_name, stats.get("iter_count")),
            solve_time_s=elapsed,
            message=status_name,
        )


class CasadiIpoptBackend(CondensedSolving, AlgebraicNLPBackend):
    NAME = "casadi-ipopt"
    DESCRIPTION = "CasADi SX model, exact sparse derivatives, Ipopt from the casadi wheel"
    Config = IpoptConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset(
        {"casadi", "external-functions", "matrix-equations", "condensed-solver"}
    )

    @classmethod
    def available(cls):
        return modules_available("casadi", hint="pip install casadi")

    def preflight(self):
        check_ipopt_options(self.config.ipopt_options(), probe_casadi_ipopt, self.NAME)

    def solver_info(self):
        """A condensed problem's solver (the direct transcription's NLP gives its own)."""
        return {**super().solver_info(), "ipopt_version": bundled_ipopt_version()}

    def new_builder(self):
        return CasadiBuilder()

    def compile(self, builder):
        return CasadiNLP(builder, self.config)
