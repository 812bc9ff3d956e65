"""casadi-rti: real-time iterations. Each closed-loop step takes one SQP iteration (a QP) from the
shifted previous solution, with the Gauss–Newton Hessian (the objective's, the constraints' second
derivatives left out), the scheme practitioners use when a full solve does not fit into the
sampling time. The first solve of a loop iterates until its step is small (`initial_iterations`).

The problem is casadi-ipopt's (`CasadiProblem`); CasADi differentiates it once for the Jacobian and
the objective's Hessian, and a CasADi QP solver (`qpsol`) solves each QP: osqp, qrqp (an active-set
method), or hpipm (a structure-exploiting interior point, acados's: the transcriber then writes the
problem stage by stage and the QP is handed over in stage order, as to fatrop). The solution applied is the iterate itself, so a step's status is `acceptable` (a
real-time iterate, by design), `optimal` where its step fell below `tol`, `error` where the QP failed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field

from ..interfaces.backend import AlgebraicNLPBackend, SolveResult
from ..interfaces.component import ComponentConfig, modules_available
from ..status import SolveStatus
from .casadi_ipopt import CasadiBuilder, DifferentiatedCasadiNLP
from .casadi_staged import BuilderOrder, StagedCasadiBuilder, StageOrder


class RTIConfig(ComponentConfig):
    iterations_per_step: int = Field(1, gt=0, description="SQP iterations (QPs) per closed-loop step")
    initial_iterations: int = Field(50, gt=0, description="at most this many for the loop's first solve")
    tol: float = Field(
        1e-8, gt=0, allow_inf_nan=False, description="a step's largest entry that counts as converged"
    )
    qpsol: Literal["osqp", "qrqp", "hpipm"] = Field(
        "osqp",
        description="CasADi's QP solver for each iteration: osqp (ADMM, to its default 1e-3 tolerances; "
        "1-3 ms a QP on Benchmark 1), qrqp (an active-set method, exact, about 120 ms there) or hpipm "
        "(an interior point over the stages, exact; the problem is then written stage by stage)",
    )
    regularization: float = Field(
        1e-8, ge=0, allow_inf_nan=False, description="added to the Hessian's diagonal (states without a cost)"
    )
    full_solve_gap: bool = Field(
        False,
        description="also iterate each step's SQP on to convergence (at most initial_iterations, from the "
        "real-time iterate) and record how far the applied input is from that full solve's, as a "
        "fraction of each input's range (`full_solve_gap` of the step record); costs the full solve's time",
    )


#: HPIPM's interior point takes every variable as bounded and, given an infinite bound, runs to its
#: iteration limit without meeting its stopping test (Benchmark 2's unbounded states): such a step
#: is bounded at this many times the variable's magnitude (plus one) instead. Measured on Benchmark
#: 2's 150 steps: 1e6 stalls it again from the setpoint change on; 1e3 and 1e2 solve every QP
UNBOUNDED_STEP = 1e3


def _finite_step_bounds(lower, upper, w):
    far = UNBOUNDED_STEP * (1.0 + np.abs(w))
    return np.maximum(lower, -far), np.minimum(upper, far)


@dataclass
class _SQP:
    """How a run of SQP iterations went."""

    done: int = 0
    qp_time: float = 0.0
    step: float = np.inf
    status: SolveStatus = SolveStatus.ACCEPTABLE


class RTINLP(DifferentiatedCasadiNLP):
    """The builder's problem solved by real-time iterations."""

    def __init__(self, builder: CasadiBuilder, config: RTIConfig):
        super().__init__(builder)
        ca = self.casadi
        self.config = config
        self.order: BuilderOrder
        if config.qpsol == "hpipm":
            assert isinstance(builder, StagedCasadiBuilder)
            self.order = StageOrder(self, builder, "casadi-rti with qpsol = 'hpipm'")
        else:
            self.order = BuilderOrder(self)
        nlp = self.order.nlp
        x, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        jacobian = ca.jacobian(g, x)
        hessian = ca.hessian(f, x)[0] + config.regularization * ca.DM.eye(self.n_variables)
        self.linearization = ca.Function("linearization", [x, p], [ca.gradient(f, x), g, jacobian, hessian])
        self.objective = ca.Function("objective", [x, p], [f])
        options: dict[str, Any] = {"error_on_fail": False}
        if config.qpsol == "qrqp":
            options.update(print_iter=False, print_header=False, print_info=False)
        elif config.qpsol == "osqp":
            options["osqp"] = {"verbose": False}
        else:
            assert isinstance(self.order, StageOrder)
            layout = self.order.layout
            options.update(N=layout.N, nx=layout.nx, nu=layout.nu, ng=layout.ng)
        self.qp = ca.conic(
            "rti_qp", config.qpsol, {"h": hessian.sparsity(), "a": jacobian.sparsity()}, options
        )
        self.solves = 0

    def solve(self, parameters, initial):
        w = self.order.solver_iterate(initial)
        p = self.parameters.pack(parameters)
        iterations = self.config.initial_iterations if self.solves == 0 else self.config.iterations_per_step
        self.solves += 1
        start = time.perf_counter()
        w, sqp = self._iterate(w, p, iterations)
        elapsed = time.perf_counter() - start
        full_solve = None
        if self.config.full_solve_gap:
            converged, _ = self._iterate(w, p, self.config.initial_iterations - sqp.done)
            full_solve = self.order.builder_values(converged)
        return SolveResult(
            status=sqp.status,
            values=self.order.builder_values(w),
            objective=float(self.objective(w, p)),
            iterations=sqp.done,
            solve_time_s=elapsed,
            message=f"{sqp.done} QP(s) in {sqp.qp_time:.4g} s, last step {sqp.step:.2e}",
            qp_time_s=sqp.qp_time,
            full_solve=full_solve,
        )

    def _iterate(self, w, p, iterations: int) -> tuple[np.ndarray, _SQP]:
        """At most `iterations` SQP steps from `w`, fewer where a step falls below `tol`."""
        sqp, lbx, ubx = _SQP(), self.order.lbx, self.order.ubx
        while sqp.done < iterations:
            sqp.done += 1
            gradient, g, jac, hess = self.linearization(w, p)
            residual = np.asarray(g).ravel()
            lower, upper = lbx - w, ubx - w
            if self.config.qpsol == "hpipm":
                lower, upper = _finite_step_bounds(lower, upper, w)
            qp_start = time.perf_counter()
            sol = self.qp(h=hess, g=gradient, a=jac, lba=-residual, uba=-residual, lbx=lower, ubx=upper)
            sqp.qp_time += time.perf_counter() - qp_start
            if not self.qp.stats().get("success", False):
                sqp.status = SolveStatus.ERROR
                break
            d = np.asarray(sol["x"]).ravel()
            w = np.clip(w + d, lbx, ubx)
            sqp.step = float(np.abs(d).max(initial=0.0))
            if sqp.step <= self.config.tol:
                sqp.status = SolveStatus.OPTIMAL
                break
        return w, sqp

    def solver_info(self) -> dict[str, Any]:
        c = self.config
        return {
            "solver": f"real-time iterations (casadi conic {c.qpsol}, Gauss-Newton)",
            "casadi_version": self.casadi.__version__,
            "rti_options": c.model_dump(),
        }


class CasadiRTIBackend(AlgebraicNLPBackend):
    NAME = "casadi-rti"
    DESCRIPTION = "real-time iterations: one Gauss-Newton SQP iteration (a CasADi QP) per closed-loop step"
    Config = RTIConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset({"casadi", "external-functions", "matrix-equations"})
    #: a solve is one iterate by design, not a converged optimum: agreement checks allow for it
    REAL_TIME_ITERATES = True

    config: RTIConfig

    @classmethod
    def available(cls):
        return modules_available("casadi", hint="pip install casadi")

    def takes_stages(self):
        return self.config.qpsol == "hpipm"

    def new_builder(self):
        return StagedCasadiBuilder() if self.takes_stages() else CasadiBuilder()

    def compile(self, builder):
        return RTINLP(builder, self.config)
