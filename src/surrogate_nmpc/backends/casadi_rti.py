"""casadi-rti: real-time iterations. Each closed-loop step takes one SQP iteration (a QP) from the
shifted previous solution, with the Gauss–Newton Hessian (the objective's, the constraints' second
derivatives left out), the scheme practitioners use when a full solve does not fit into the
sampling time. The first solve of a loop iterates until its step is small (`initial_iterations`).

The problem is casadi-ipopt's (`CasadiProblem`); CasADi differentiates it once for the Jacobian and
the objective's Hessian, and a CasADi QP solver (`qpsol`: osqp, or qrqp, an active-set method)
solves each QP. The solution applied is the iterate itself, so a step's status is `acceptable` (a
real-time iterate, by design), `optimal` where its step fell below `tol`, `error` where the QP failed.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
from pydantic import Field

from ..interfaces.backend import AlgebraicNLPBackend, SolveResult
from ..interfaces.component import ComponentConfig, modules_available
from ..status import SolveStatus
from .casadi_ipopt import CasadiBuilder, DifferentiatedCasadiNLP


class RTIConfig(ComponentConfig):
    iterations_per_step: int = Field(1, gt=0, description="SQP iterations (QPs) per closed-loop step")
    initial_iterations: int = Field(50, gt=0, description="at most this many for the loop's first solve")
    tol: float = Field(
        1e-8, gt=0, allow_inf_nan=False, description="a step's largest entry that counts as converged"
    )
    qpsol: Literal["osqp", "qrqp"] = Field(
        "osqp",
        description="CasADi's QP solver for each iteration: osqp (ADMM, to its default 1e-3 tolerances; "
        "1-3 ms a QP on Benchmark 1) or qrqp (an active-set method, exact, about 120 ms there)",
    )
    regularization: float = Field(
        1e-8, ge=0, allow_inf_nan=False, description="added to the Hessian's diagonal (states without a cost)"
    )


class RTINLP(DifferentiatedCasadiNLP):
    """The builder's problem solved by real-time iterations."""

    def __init__(self, builder: CasadiBuilder, config: RTIConfig):
        super().__init__(builder)
        ca, nlp = self.casadi, self.differentiated
        self.config = config
        self.lbx, self.ubx = self.problem.lbx, self.problem.ubx
        x, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        jacobian = ca.jacobian(g, x)
        hessian = ca.hessian(f, x)[0] + config.regularization * ca.DM.eye(self.n_variables)
        self.linearization = ca.Function("linearization", [x, p], [ca.gradient(f, x), g, jacobian, hessian])
        self.objective = ca.Function("objective", [x, p], [f])
        options: dict[str, Any] = {"error_on_fail": False}
        if config.qpsol == "qrqp":
            options.update(print_iter=False, print_header=False, print_info=False)
        else:
            options["osqp"] = {"verbose": False}
        self.qp = ca.conic(
            "rti_qp", config.qpsol, {"h": hessian.sparsity(), "a": jacobian.sparsity()}, options
        )
        self.solves = 0

    def solve(self, parameters, initial):
        w = np.clip(self.variables.pack(initial), self.lbx, self.ubx)
        p = self.parameters.pack(parameters)
        iterations = self.config.initial_iterations if self.solves == 0 else self.config.iterations_per_step
        self.solves += 1
        start = time.perf_counter()
        qp_time, step, done, status = 0.0, np.inf, 0, SolveStatus.ACCEPTABLE
        while done < iterations:
            done += 1
            gradient, g, jac, hess = self.linearization(w, p)
            residual = np.asarray(g).ravel()
            qp_start = time.perf_counter()
            sol = self.qp(
                h=hess,
                g=gradient,
                a=jac,
                lba=-residual,
                uba=-residual,
                lbx=self.lbx - w,
                ubx=self.ubx - w,
            )
            qp_time += time.perf_counter() - qp_start
            if not self.qp.stats().get("success", False):
                status = SolveStatus.ERROR
                break
            d = np.asarray(sol["x"]).ravel()
            w = np.clip(w + d, self.lbx, self.ubx)
            step = float(np.abs(d).max(initial=0.0))
            if step <= self.config.tol:
                status = SolveStatus.OPTIMAL
                break
        elapsed = time.perf_counter() - start
        return SolveResult(
            status=status,
            values=self.variables.unpack(w),
            objective=float(self.objective(w, p)),
            iterations=done,
            solve_time_s=elapsed,
            message=f"{done} QP(s) in {qp_time:.4g} s, last step {step:.2e}",
        )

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

    def new_builder(self):
        return CasadiBuilder()

    def compile(self, builder):
        return RTINLP(builder, self.config)
