"""casadi-fatrop: the CasADi problem of casadi-ipopt solved by fatrop, an interior-point method that
factorises the KKT system stage by stage (a Riccati recursion over dense per-stage blocks) where
Ipopt's MUMPS sees one general sparse matrix.

The transcriber writes the problem stage by stage on this backend and `casadi_staged` hands it to
fatrop in stage order, with fatrop's stage sizes (`structure_detection = "manual"`).
"""

from __future__ import annotations

import functools
import time
from typing import Any

from pydantic import Field, field_validator
from pydantic_core import PydanticCustomError

from ..errors import ConfigError
from ..interfaces.backend import AlgebraicNLPBackend, SolveResult
from ..interfaces.component import ComponentConfig, modules_available
from ..status import fatrop_status
from .casadi_ipopt import DifferentiatedCasadiNLP
from .casadi_staged import StagedCasadiBuilder, StageOrder
from .option_passthrough import FATROP_PASSED, refused_option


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


class FatropNLP(DifferentiatedCasadiNLP):
    """The builder's problem in stage order, solved by fatrop through `nlpsol`."""

    def __init__(self, builder: StagedCasadiBuilder, config: FatropConfig):
        super().__init__(builder)
        self.config = config
        self.order = StageOrder(self, builder, "casadi-fatrop")
        self._make_solver()

    def _make_solver(self):
        layout = self.order.layout
        options = {
            "structure_detection": "manual",
            "nx": layout.nx,
            "nu": layout.nu,
            "ng": layout.ng,
            "N": layout.N,
            "fatrop": self.config.fatrop_options(),
            "print_time": False,
        }
        self.solver = self.casadi.nlpsol("solver", "fatrop", self.order.nlp, options)

    def solve(self, parameters, initial):
        order = self.order
        x0 = order.solver_iterate(initial)
        p = self.parameters.pack(parameters)
        start = time.perf_counter()
        try:
            sol = self.solver(x0=x0, p=p, lbx=order.lbx, ubx=order.ubx, lbg=0.0, ubg=0.0)
        except RuntimeError as exc:  # fatrop raises where Ipopt would return an error status
            elapsed = time.perf_counter() - start
            message = str(exc).strip().splitlines()[-1]
            values = self.variables.unpack(self.variables.pack(initial))
            return SolveResult(fatrop_status(-1), values, float("nan"), None, elapsed, message)
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        flag = int(stats.get("fatrop", {}).get("return_flag", stats.get("return_status", -1)))
        return SolveResult(
            status=fatrop_status(flag),
            values=order.builder_values(sol["x"]),
            objective=float(sol["f"]),
            iterations=stats.get("iter_count"),
            solve_time_s=elapsed,
            message=f"fatrop return flag {flag}",
        )

    def solver_info(self) -> dict[str, Any]:
        layout = self.order.layout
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
        return StagedCasadiBuilder()

    def compile(self, builder):
        return FatropNLP(builder, self.config)
