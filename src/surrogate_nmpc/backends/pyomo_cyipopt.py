"""Pyomo models solved by the real Ipopt (cyipopt) with exact derivatives and no ASL.

The model is compiled once (`CompiledPyomoModel`); every solve re-reads the mutable parameters,
starts from the given point and calls Ipopt through cyipopt's problem interface.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from ..interfaces.backend import AlgebraicNLPBackend
from ..interfaces.component import Availability, modules_available
from ..status import ipopt_status_name
from .ipopt_options import IpoptConfig, check_ipopt_options
from .option_passthrough import NO_OPTIONS_FILE
from .pyomo_compile import CompiledPyomoNLP
from .pyomo_model import PyomoBuilder


class CyipoptConfig(IpoptConfig):
    warm_start_multipliers: bool = Field(
        False, description="also pass the previous step's multipliers (with Ipopt's warm_start_init_point)"
    )


class _ProbeProblem:
    """min (w - 1)^2: enough for Ipopt to say whether it takes a set of options."""

    def objective(self, w):
        return (w[0] - 1.0) ** 2

    def gradient(self, w):
        return np.array([2.0 * (w[0] - 1.0)])

    def constraints(self, w):
        return np.zeros(0)

    def jacobian(self, w):
        return np.zeros(0)


def probe_cyipopt(options: dict) -> str | None:
    """What cyipopt's Ipopt says of `options` on a one-variable problem (None: it takes them)."""
    import cyipopt

    problem = cyipopt.Problem(n=1, m=0, problem_obj=_ProbeProblem(), lb=[-10.0], ub=[10.0])
    for key, value in (*options.items(), ("print_level", 0), ("sb", "yes"), *NO_OPTIONS_FILE.items()):
        try:
            problem.add_option(key, value)
        except TypeError:  # cyipopt's word for an unknown option or a value of the wrong type
            return f"{key} = {value!r} is not an option of this type (see Ipopt's option list)"
    _, info = problem.solve(np.array([0.0]))
    return "Invalid_Option" if info["status"] == -12 else None


class _IpoptProblem:
    """cyipopt's callback interface over a compiled model at fixed parameter values."""

    def __init__(self, compiled, p):
        self.c, self.p = compiled, p
        self.iterations = 0

    def objective(self, w):
        return self.c.objective(w, self.p)

    def gradient(self, w):
        return self.c.gradient(w, self.p)

    def constraints(self, w):
        return self.c.constraints(w, self.p)

    def jacobian(self, w):
        return self.c.jacobian(w, self.p)

    def jacobianstructure(self):
        return self.c.jacobian_structure

    def hessian(self, w, lagrange, obj_factor):
        return self.c.hessian(w, self.p, np.asarray(lagrange), obj_factor)

    def hessianstructure(self):
        return self.c.hessian_structure

    def intermediate(self, alg_mod, iter_count, *args):
        self.iterations = iter_count
        return True


class CyipoptNLP(CompiledPyomoNLP):
    def __init__(self, builder: PyomoBuilder, config: CyipoptConfig):
        super().__init__(builder, config)
        self.multipliers = None
        self.set_ipopt_config(config)

    def set_ipopt_config(self, config: CyipoptConfig) -> None:
        """Solve with these Ipopt options from now on, the compiled model kept (a benchmark compares
        linear solvers on one build): cyipopt cannot unset an option, so the problem is made anew."""
        self.config = config
        self._callbacks, self._problem = self._make_problem()

    def _make_problem(self):
        """One cyipopt problem for the controller's lifetime; each solve only changes `p` and the start."""
        import cyipopt

        c = self.compiled
        callbacks = _IpoptProblem(c, c.parameter_values())
        problem = cyipopt.Problem(n=c.n, m=c.m, problem_obj=callbacks, lb=c.lbx, ub=c.ubx, cl=c.lbg, cu=c.ubg)
        for key, value in self.ipopt_options().items():
            problem.add_option(key, value)
        return callbacks, problem

    def solve(self, parameters, initial):
        w0, p = self.start(parameters, initial)
        callbacks, problem = self._callbacks, self._problem
        callbacks.p, callbacks.iterations = p, None
        kwargs = {}
        if self.config.warm_start_multipliers and self.multipliers is not None:
            problem.add_option("warm_start_init_point", "yes")
            kwargs = dict(zip(("lagrange", "zl", "zu"), self.multipliers))
        start = time.perf_counter()
        w, info = problem.solve(w0, **kwargs)
        elapsed = time.perf_counter() - start
        status_name = ipopt_status_name(int(info["status"]))
        result = self.result(status_name, w, info["obj_val"], callbacks.iterations, elapsed)
        if result.status.success:
            self.multipliers = (info["mult_g"], info["mult_x_L"], info["mult_x_U"])
        return result

    def solver_info(self):
        import cyipopt

        return {
            "solver": "ipopt (cyipopt, Pyomo compiled to CasADi, no ASL)",
            "ipopt_version": ".".join(map(str, cyipopt.IPOPT_VERSION)),
            "cyipopt_version": cyipopt.__version__,
            "ipopt_options": self.ipopt_options(),
            "linear_solver": self.config.linear_solver_used(),
            "exact_hessian": self.compiled.exact_hessian,
        }


class PyomoCyipoptBackend(AlgebraicNLPBackend):
    NAME = "pyomo-cyipopt"
    DESCRIPTION = "Pyomo model compiled to CasADi for exact derivatives (no ASL), solved by cyipopt's Ipopt; grey boxes supported"
    Config = CyipoptConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset({"pyomo", "grey-box", "external-functions"})

    @classmethod
    def available(cls) -> Availability:
        return modules_available("pyomo", "casadi", "cyipopt", hint="pip install pyomo casadi cyipopt-wheels")

    def preflight(self):
        check_ipopt_options(self.config.ipopt_options(), probe_cyipopt, self.NAME)

    def new_builder(self):
        return PyomoBuilder()

    def compile(self, builder):
        return CyipoptNLP(builder, self.config)
