"""A condensed problem (`ShootingNLP`: the inputs as the only variables, the model rolled out inside
every evaluation) solved by the Ipopt inside the casadi wheel, for the `condensed` transcriber.

Ipopt sees a small dense problem: n = M n_u variables, a dense Jacobian of the rolled-out states'
bounds, and the Hessian the problem gives (a Gauss–Newton one), or its own L-BFGS estimate without
one. The callbacks are made once per problem size and read the NLP of the current solve from a
holder, so that a closed loop makes its solver once.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..interfaces.backend import ShootingNLP, SolveResult
from ..status import ipopt_status
from .casadi_external import _evaluator_class
from .ipopt_options import reported_iterations


class CondensedSolver:
    """One nlpsol for condensed problems of n variables and m constraints; `minimize` solves one."""

    def __init__(self, n: int, m: int, with_hessian: bool, ipopt_options: dict[str, Any]):
        import casadi as ca

        self.n, self.m, self.with_hessian = n, m, with_hessian
        self.problem: ShootingNLP | None = None
        Evaluator = _evaluator_class(ca)  # noqa: N806  (a class)
        dense = ca.Sparsity.dense

        def current(part: str) -> Any:
            """The current solve's function `part` (`CondensedSolving.minimize` checks they are given)."""
            return getattr(self.problem, part)

        objective = Evaluator("objective", (n,), dense(1, 1), None, lambda v: [current("objective")(v)])
        gradient = Evaluator("gradient", (n,), dense(n, 1), None, lambda v: current("gradient")(v))
        constraints = Evaluator("constraints", (n,), dense(m, 1), None, lambda v: current("constraints")(v))
        # CasADi's dense matrices are column-major; the problem's Jacobian is (m, n) row-major
        jacobian = Evaluator(
            "constraints_jacobian",
            (n,),
            dense(m, n),
            None,
            lambda v: current("constraints_jacobian")(v).T.ravel(),
        )
        self.callbacks = [objective, gradient, constraints, jacobian]
        x, p = ca.MX.sym("v", n), ca.MX.sym("p", 0)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", m)
        options: dict[str, Any] = {
            "grad_f": ca.Function("nlp_grad_f", [x, p], [objective(x), gradient(x)]),
            "jac_g": ca.Function("nlp_jac_g", [x, p], [constraints(x), jacobian(x)]),
            "no_nlp_grad": True,  # the callbacks have no reverse mode; Ipopt's own multipliers serve
            "print_time": False,
        }
        if with_hessian:
            hessian = Evaluator(
                "hessian",
                (n, 1, m),
                dense(n, n),
                None,
                lambda v, factor, lam: current("hessian")(v, float(factor[0]), lam).T.ravel(),
            )
            self.callbacks.append(hessian)
            options["hess_lag"] = ca.Function(
                "nlp_hess_l", [x, p, lam_f, lam_g], [ca.triu(hessian(x, lam_f, lam_g))]
            )
        else:
            ipopt_options = {**ipopt_options, "hessian_approximation": "limited-memory"}
        options["ipopt"] = ipopt_options
        nlp = {"x": x, "p": p, "f": objective(x), "g": constraints(x)}
        self.ipopt_options = ipopt_options
        self.solver = ca.nlpsol("condensed", "ipopt", nlp, options)

    def minimize(self, problem: ShootingNLP, initial: np.ndarray) -> SolveResult:
        self.problem = problem
        start = time.perf_counter()
        try:
            ranged = problem.constraints_lower is not None
            lbg: Any = problem.constraints_lower if ranged else 0.0
            ubg: Any = problem.constraints_upper if ranged else np.inf
            sol = self.solver(x0=initial, lbx=problem.lower, ubx=problem.upper, lbg=lbg, ubg=ubg)
        finally:
            self.problem = None
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        status_name = stats.get("return_status", "unknown")
        return SolveResult(
            status=ipopt_status(status_name),
            values={"v": np.asarray(sol["x"], dtype=float).ravel()},
            objective=float(sol["f"]),
            iterations=reported_iterations(status_name, stats.get("iter_count")),
            solve_time_s=elapsed,
            message=status_name,
        )


class CondensedSolving:
    """What an Ipopt backend adds to solve condensed problems (`condensed-solver`): one solver per
    problem shape, made at the first solve."""

    config: Any  # the backend's IpoptConfig
    _condensed: CondensedSolver | None = None

    def minimize(self, problem: ShootingNLP, initial: np.ndarray) -> SolveResult:
        if problem.gradient is None or problem.constraints_jacobian is None:
            raise ValueError("a condensed problem for Ipopt needs its exact gradient and constraint Jacobian")
        n, m = len(initial), len(problem.constraints(initial))
        with_hessian = problem.hessian is not None
        solver = self._condensed
        if solver is None or (solver.n, solver.m, solver.with_hessian) != (n, m, with_hessian):
            solver = self._condensed = CondensedSolver(n, m, with_hessian, self.config.ipopt_options())
        return solver.minimize(problem, initial)

    def solver_info(self) -> dict[str, Any]:
        solver = self._condensed
        options = solver.ipopt_options if solver is not None else self.config.ipopt_options()
        return {"solver": "ipopt (casadi nlpsol, condensed)", "ipopt_options": options}
