"""SciPy's SLSQP for single shooting (the reference study used `fmin_slsqp`)."""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field
from scipy.optimize import minimize

from ..interfaces.backend import ShootingBackend, SolveResult
from ..interfaces.component import ComponentConfig
from ..status import slsqp_status


class SLSQPConfig(ComponentConfig):
    ftol: float = Field(
        1e-6, gt=0, allow_inf_nan=False, description="SLSQP `ftol` (fmin_slsqp's `acc`; 1e-6 is its default)"
    )
    maxiter: int = Field(100, gt=0)
    finite_difference_step: float = Field(
        1.4901161193847656e-08,
        gt=0,
        allow_inf_nan=False,
        description="step of the solver's own finite differences",
    )


class SLSQPBackend(ShootingBackend):
    NAME = "scipy-slsqp"
    DESCRIPTION = "scipy.optimize.minimize(method='SLSQP') for single shooting"
    Config = SLSQPConfig

    def solver_info(self):
        import scipy

        c = self.config
        return {
            "solver": "SLSQP (scipy.optimize.minimize)",
            "scipy_version": scipy.__version__,
            "options": {"ftol": c.ftol, "maxiter": c.maxiter, "eps": c.finite_difference_step},
        }

    def minimize(self, problem, initial):
        c = self.config
        constraint = {"type": "ineq", "fun": problem.constraints}
        if problem.constraints_jacobian is not None:
            constraint["jac"] = problem.constraints_jacobian
        start = time.perf_counter()
        res = minimize(
            problem.objective,
            initial,
            method="SLSQP",
            jac=problem.gradient,
            bounds=list(zip(problem.lower, problem.upper)),
            constraints=[constraint],
            options={"ftol": c.ftol, "maxiter": c.maxiter, "eps": c.finite_difference_step},
        )
        elapsed = time.perf_counter() - start
        return SolveResult(
            status=slsqp_status(res.status),
            values={"v": np.asarray(res.x, dtype=float)},
            objective=float(res.fun),
            iterations=int(res.nit),
            solve_time_s=elapsed,
            message=str(res.message),
        )
