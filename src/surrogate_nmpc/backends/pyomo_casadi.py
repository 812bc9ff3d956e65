"""Pyomo models solved by the Ipopt inside the casadi wheel: the Ipopt loop and the evaluations in C++.

The same compilation as pyomo-cyipopt (`CompiledPyomoModel`: the model's expressions as CasADi SX)
is handed to `casadi.nlpsol`, so no Python callback runs per iteration for the algebraic part.
Grey boxes (how EFE enters Pyomo, and any user's `ExternalGreyBoxBlock`) become CasADi callbacks,
with grad_f, jac_g and hess_lag assembled by hand as `casadi-ipopt` does for external equations.
"""

from __future__ import annotations

import time

import numpy as np

from ..interfaces.backend import AlgebraicNLPBackend
from ..interfaces.component import Availability, modules_available
from .casadi_ipopt import NlpsolIpopt, probe_casadi_ipopt
from .ipopt_options import IpoptConfig, check_ipopt_options
from .pyomo_compile import CompiledPyomoNLP
from .pyomo_model import PyomoBuilder


class PyomoCasadiNLP(NlpsolIpopt, CompiledPyomoNLP):
    SOLVER = "ipopt (casadi nlpsol, Pyomo compiled to CasADi, no ASL)"

    def __init__(self, builder: PyomoBuilder, config: IpoptConfig):
        import casadi as ca

        from .casadi_external import external_nlp_functions, make_callbacks

        super().__init__(builder, config)
        self.casadi = ca
        c = self.compiled
        externals = [
            (e.equations, make_callbacks(e.equations, f"grey_box_{k}", e.index, c.n))
            for k, e in enumerate(c.externals)
        ]
        self._callbacks = [cb for *_, cbs in externals for cb in cbs]  # CasADi holds no Python references
        self._nlp, self._derivative_options = external_nlp_functions(
            ca,
            c.w,
            c.p,
            c.f,
            c.g,
            externals,
            jacobian=c.jac_g,
            hessian=(c.sigma, c.lam, c.hess_lag),
            exact_hessian=c.exact_hessian,
        )
        self.set_ipopt_config(config)

    def solve(self, parameters, initial):
        w0, p = self.start(parameters, initial)
        c = self.compiled
        start = time.perf_counter()
        sol = self.solver(x0=w0, p=p, lbx=c.lbx, ubx=c.ubx, lbg=c.lbg, ubg=c.ubg)
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        w = np.asarray(sol["x"], dtype=float).ravel()
        return self.result(
            stats.get("return_status", "unknown"), w, sol["f"], stats.get("iter_count"), elapsed
        )

    def solver_info(self):
        return {**super().solver_info(), "exact_hessian": self.compiled.exact_hessian}


class PyomoCasadiBackend(AlgebraicNLPBackend):
    NAME = "pyomo-casadi"
    DESCRIPTION = (
        "Pyomo model compiled to CasADi, solved by the casadi wheel's Ipopt (nlpsol, evaluations in C++); "
        "grey boxes through CasADi callbacks"
    )
    Config = IpoptConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset({"pyomo", "grey-box", "external-functions"})

    @classmethod
    def available(cls) -> Availability:
        return modules_available("pyomo", "casadi", hint="pip install pyomo casadi")

    def preflight(self):
        check_ipopt_options(self.config.ipopt_options(), probe_casadi_ipopt, self.NAME)

    def new_builder(self):
        return PyomoBuilder()

    def compile(self, builder):
        return PyomoCasadiNLP(builder, self.config)
