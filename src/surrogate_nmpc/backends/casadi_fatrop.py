"""casadi-fatrop: the CasADi problem of casadi-ipopt solved by fatrop, an interior-point method that
factorises the KKT system stage by stage (a Riccati recursion over dense per-stage blocks) where
Ipopt's MUMPS sees one general sparse matrix.

The transcriber writes the problem stage by stage on this backend (`stage-structure`,
`StagedDirectProblem`); `stage_structure.stage_layout` orders the variables and rows as fatrop
wants them and the NLP is handed over in that order, its derivative Functions permuted with it.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import numpy as np
from pydantic import Field, field_validator
from pydantic_core import PydanticCustomError

from ..errors import ConfigError
from ..interfaces.backend import AlgebraicNLPBackend, SolveResult, Stages
from ..interfaces.component import ComponentConfig, modules_available
from ..status import fatrop_status
from .casadi_ipopt import CasadiBuilder, DifferentiatedCasadiNLP
from .option_passthrough import FATROP_PASSED, refused_option
from .stage_structure import StageLayout, stage_layout


class FatropConfig(ComponentConfig):
    tol: float = Field(1e-8, gt=0, allow_inf_nan=False, description="fatrop `tol`")
    max_iter: int = Field(3000, gt=0)
    print_level: int = Field(0, ge=0, le=10)
    options: dict[str, int | float | str] = Field(
        default_factory=dict,
        description="further fatrop options, passed through unchanged: those of "
        "backends.option_passthrough.FATROP_PASSED (none names a file or a library)",
    )

    @field_validator("options")
    @classmethod
    def _only_passed_options(cls, options):
        if problem := refused_option(options, FATROP_PASSED):
            raise PydanticCustomError("solver_option", problem)
        return options

    def fatrop_options(self) -> dict[str, int | float | str]:
        if problem := refused_option(self.options, FATROP_PASSED):  # a copy made unvalidated
            raise ConfigError(f"backend options: {problem}")
        return {"tol": self.tol, "max_iter": self.max_iter, "print_level": self.print_level, **self.options}


def _one_stage_problem(ca):
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    nlp = {"x": ca.vertcat(x, u, ca.SX.sym("x1")), "f": x**2 + u**2}
    nlp["f"] += nlp["x"][2] ** 2
    nlp["g"] = ca.vertcat(nlp["x"][2] - x - u, x - 1)
    structure = {"structure_detection": "manual", "nx": [1, 1], "nu": [1, 0], "ng": [1, 0], "N": 1}
    return nlp, structure


@functools.cache
def _probe(items: tuple) -> str | None:
    import casadi as ca

    nlp, structure = _one_stage_problem(ca)
    try:
        solver = ca.nlpsol(
            "options_probe", "fatrop", nlp, {**structure, "fatrop": dict(items), "print_time": False}
        )
        solver(x0=0, lbg=0, ubg=0)
    except RuntimeError as exc:
        return str(exc).strip().splitlines()[-1].split(": ", 1)[-1]
    return None


def probe_fatrop(options: dict) -> str | None:
    """What the casadi wheel's fatrop says of `options` on a one-stage problem (None: it takes them)."""
    return _probe(tuple(sorted({**options, "print_level": 0}.items())))


class FatropBuilder(CasadiBuilder):
    PROVIDES = CasadiBuilder.PROVIDES | frozenset({"stage-structure"})

    def __init__(self):
        super().__init__()
        self.stages: Stages | None = None

    def declare_stages(self, stages):
        self.stages = stages


def _sparsity_triplet(sparsity) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = sparsity.get_triplet()
    return np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)


def _inverse(order: np.ndarray) -> np.ndarray:
    inverse = np.empty_like(order)
    inverse[order] = np.arange(order.size)
    return inverse


class FatropNLP(DifferentiatedCasadiNLP):
    """The builder's problem in stage order, solved by fatrop through `nlpsol`."""

    def __init__(self, builder: FatropBuilder, config: FatropConfig):
        if builder.stages is None:
            raise ConfigError("casadi-fatrop needs a problem written stage by stage (transcriber 'direct')")
        super().__init__(builder)
        self.config = config
        ca, problem, nlp = self.casadi, self.problem, self.differentiated
        stages = Stages(
            states=[problem.columns(s) for s in builder.stages.states],
            controls=[problem.columns(c) for c in builder.stages.controls],
        )
        self.layout = stage_layout(
            stages, problem.n_variables, int(nlp["g"].numel()), *self._sparsities(ca, nlp)
        )
        self._nlp = self._in_stage_order(ca, nlp, self.layout)
        order = self.layout.variable_order
        self.lbx, self.ubx = problem.lbx[order], problem.ubx[order]
        self._check_dynamics(ca)
        self._make_solver()

    @staticmethod
    def _sparsities(ca, nlp):
        """(Jacobian, Hessian) nonzeros of the NLP in the builder's order."""
        w, g = nlp["x"], nlp["g"]
        lam = type(w).sym("lam", g.numel())
        hessian = ca.jacobian_sparsity(ca.gradient(nlp["f"] + ca.dot(lam, g), w), w)
        return _sparsity_triplet(ca.jacobian_sparsity(g, w)), _sparsity_triplet(hessian)

    @staticmethod
    def _in_stage_order(ca, nlp, layout: StageLayout) -> dict:
        """The NLP with its variables and rows in the layout's order."""
        order, rows = layout.variable_order.tolist(), layout.row_order.tolist()
        if isinstance(nlp["x"], ca.SX):  # reorder the symbols and rows themselves
            return {"x": nlp["x"][order], "p": nlp["p"], "f": nlp["f"], "g": nlp["g"][rows]}
        v = ca.MX.sym("x", nlp["x"].numel())
        in_builder_order = ca.Function("in_builder_order", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
        f, g = in_builder_order(v[_inverse(layout.variable_order).tolist()], nlp["p"])
        return {"x": v, "p": nlp["p"], "f": f, "g": g[rows]}

    def _check_dynamics(self, ca):
        """Refuse dynamics rows whose coefficient on x_{k+1} is not 1 (fatrop reads them as x_{k+1} - F)."""
        layout = self.layout
        if not layout.dynamics.size:
            return
        x, p = self._nlp["x"], self._nlp["p"]
        rows = ca.Function(
            "dynamics_jacobian", [x, p], [ca.jacobian(self._nlp["g"][layout.dynamics.tolist()], x)]
        )
        coefficients = np.asarray(rows(np.clip(0.0, self.lbx, self.ubx), np.zeros(p.numel())).full())
        found = coefficients[np.arange(layout.dynamics.size), layout.next_states]
        if not np.allclose(found, 1.0, rtol=0, atol=1e-12):
            raise ConfigError(
                "the step model's rows are not x_{k+1} - F(x_k, u_k) (their coefficient on x_{k+1} "
                f"is {found[~np.isclose(found, 1.0)][0]:g}, not 1): transcriber option stages = 'lifted'"
            )

    def _make_solver(self):
        layout = self.layout
        options = {
            "structure_detection": "manual",
            "nx": layout.nx,
            "nu": layout.nu,
            "ng": layout.ng,
            "N": layout.N,
            "fatrop": self.config.fatrop_options(),
            "print_time": False,
        }
        self.solver = self.casadi.nlpsol("solver", "fatrop", self._nlp, options)

    def solve(self, parameters, initial):
        order = self.layout.variable_order
        x0 = np.clip(self.variables.pack(initial)[order], self.lbx, self.ubx)
        p = self.parameters.pack(parameters)
        start = time.perf_counter()
        try:
            sol = self.solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        except RuntimeError as exc:  # fatrop raises where Ipopt would return an error status
            elapsed = time.perf_counter() - start
            message = str(exc).strip().splitlines()[-1]
            values = self.variables.unpack(self.variables.pack(initial))
            return SolveResult(fatrop_status(-1), values, float("nan"), None, elapsed, message)
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        flag = int(stats.get("fatrop", {}).get("return_flag", stats.get("return_status", -1)))
        solution = np.empty(self.n_variables)
        solution[order] = np.asarray(sol["x"]).ravel()
        return SolveResult(
            status=fatrop_status(flag),
            values=self.variables.unpack(solution),
            objective=float(sol["f"]),
            iterations=stats.get("iter_count"),
            solve_time_s=elapsed,
            message=f"fatrop return flag {flag}",
        )

    def solver_info(self) -> dict[str, Any]:
        layout = self.layout
        return {
            "solver": "fatrop (casadi nlpsol)",
            "casadi_version": self.casadi.__version__,
            "fatrop_options": self.config.fatrop_options(),
            "stages": {"N": layout.N, "nx": max(layout.nx), "nu": max(layout.nu), "ng": max(layout.ng)},
        }


class CasadiFatropBackend(AlgebraicNLPBackend):
    NAME = "casadi-fatrop"
    DESCRIPTION = (
        "the CasADi model of casadi-ipopt, written stage by stage and solved by fatrop (Riccati KKT)"
    )
    Config = FatropConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset(
        {"casadi", "external-functions", "matrix-equations", "stage-structure"}
    )

    config: FatropConfig

    @classmethod
    def available(cls):
        return modules_available("casadi", hint="pip install casadi")

    def preflight(self):
        if problem := probe_fatrop(self.config.fatrop_options()):
            raise ConfigError(f"backend {self.NAME!r}: fatrop refused the options: {problem}")

    def new_builder(self):
        return FatropBuilder()

    def compile(self, builder):
        return FatropNLP(builder, self.config)
