"""Pyomo's own cyipopt solver (PyNumero), which needs the compiled `pynumero_ASL` library.

Where the library is missing this backend is listed as unavailable with the command that builds
it; the `pyomo-cyipopt` backend solves the same models without it.
"""

from __future__ import annotations

import ctypes.util
import os
import time
from pathlib import Path

from ..interfaces.backend import AlgebraicNLPBackend, CompiledNLP, SolveResult
from ..interfaces.component import Availability, modules_available
from ..status import pyomo_status
from .ipopt_options import IpoptConfig, IpoptLog
from .pyomo_compile import ModelContents
from .pyomo_model import PyomoBuilder


def asl_available() -> bool:
    """Look for the library where Pyomo's `build-extensions` puts it, without importing Pyomo."""
    config_dir = Path(os.environ.get("PYOMO_CONFIG_DIR", Path.home() / ".pyomo"))
    names = ("libpynumero_ASL.so", "libpynumero_ASL.dylib", "pynumero_ASL.dll")
    if any((config_dir / sub / name).exists() for sub in ("lib", "bin") for name in names):
        return True
    return ctypes.util.find_library("pynumero_ASL") is not None


class PyNumeroNLP(IpoptLog, CompiledNLP):
    def __init__(self, builder: PyomoBuilder, config: IpoptConfig):
        import pyomo.environ as pyo

        self.pyo, self.builder = pyo, builder
        self.set_ipopt_config(config)
        contents = ModelContents(builder.model, builder.builder_variable_data())
        self.n_variables, self.n_constraints = len(contents.variables), contents.n_rows

    def set_ipopt_config(self, config: IpoptConfig) -> None:
        """Solve with these Ipopt options from now on: a new Pyomo solver holds them."""
        self.config = config
        self.solver = self.pyo.SolverFactory("cyipopt")
        for key, value in self.ipopt_options().items():
            self.solver.config.options[key] = value

    def solve(self, parameters, initial):
        self.builder.set_parameters(parameters)
        self.builder.set_initial(initial)
        start = time.perf_counter()
        results = self.solver.solve(self.builder.model, load_solutions=True)
        elapsed = time.perf_counter() - start
        message = str(results.solver.message)
        status = pyomo_status(results.solver.termination_condition)
        return SolveResult(
            status=status,
            values=self.builder.read_values(),
            objective=float(self.pyo.value(self.builder.model.objective)),
            iterations=count
            if isinstance(count := getattr(results.solver, "iterations", None), int)
            else None,
            solve_time_s=elapsed,
            message=message,
        )

    def solver_info(self):
        return {
            "solver": "ipopt (Pyomo cyipopt solver, PyNumero ASL)",
            "ipopt_options": self.ipopt_options(),
            "linear_solver": self.config.linear_solver_used(),
        }


class PyNumeroBackend(AlgebraicNLPBackend):
    NAME = "pynumero"
    DESCRIPTION = "Pyomo's own cyipopt solver through PyNumero (needs pynumero_ASL)"
    Config = IpoptConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset({"pyomo", "grey-box", "external-functions"})

    @classmethod
    def available(cls) -> Availability:
        base = modules_available("pyomo", "cyipopt", hint="pip install pyomo cyipopt-wheels")
        if not base:
            return base
        if not asl_available():
            return Availability(
                False,
                "needs the pynumero_ASL library: run `pyomo build-extensions` (downloads and compiles the ASL)",
            )
        return Availability(True)

    def new_builder(self):
        return PyomoBuilder()

    def compile(self, builder):
        return PyNumeroNLP(builder, self.config)
