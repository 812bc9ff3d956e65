"""Pyomo's standard solver path: write an .nl file, run an AMPL-protocol solver, read the .sol back.

`ipopt` is used where an executable is on PATH; otherwise `ripopt` (an interior-point solver in
Rust shipped by the `pyomo-ripopt` wheel). The chosen solver and its version go into the summary.
"""

from __future__ import annotations

import re
import shutil
import tempfile
import time
import weakref
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import Field

from ..errors import ConfigError, UnavailablePluginError
from ..interfaces.backend import AlgebraicNLPBackend, CompiledNLP, SolveResult
from ..interfaces.component import Availability, modules_available
from ..status import pyomo_status
from .ipopt_options import IpoptConfig, IpoptLog
from .option_passthrough import IPOPT_PASSED, RIPOPT_PASSED
from .pyomo_compile import ModelContents
from .pyomo_model import PyomoBuilder

#: options ripopt does not understand (it warns and ignores them; it reads no options file and writes
#: no log file); not passed to it
_RIPOPT_UNKNOWN = {
    "acceptable_tol",
    "linear_solver",
    "mumps_pivot_order",
    "sb",
    "option_file_name",
    "output_file",
    "file_print_level",
}
_ITERATIONS = (re.compile(r"Number of Iterations\.*:\s*(\d+)"), re.compile(r"^iterations:\s*(\d+)", re.M))


class PyomoNLConfig(IpoptConfig):
    solver: Literal["auto", "ipopt", "ripopt"] = Field(
        "auto", description="auto: ipopt if an executable is on PATH, else ripopt"
    )

    PASSED_OPTIONS: ClassVar[frozenset[str]] = IPOPT_PASSED | RIPOPT_PASSED

    @classmethod
    def defaults_for(cls, hints):
        """None: ripopt takes no linear solver, and an ipopt executable's build was not measured."""
        return {}


def _ripopt_available() -> bool:
    return modules_available("pyomo_ripopt").ok


def resolve_solver(name: str) -> str:
    if name == "auto":
        if shutil.which("ipopt"):
            return "ipopt"
        if _ripopt_available():
            return "ripopt"
        raise UnavailablePluginError(
            "backend 'pyomo-nl': no nl-file solver found: install ipopt on PATH or `pip install pyomo-ripopt`"
        )
    if name == "ipopt" and not shutil.which("ipopt"):
        raise UnavailablePluginError(
            "backend 'pyomo-nl': solver 'ipopt' requested but no ipopt executable is on PATH"
        )
    if name == "ripopt" and not _ripopt_available():
        raise UnavailablePluginError(
            "backend 'pyomo-nl': solver 'ripopt' requested but pyomo-ripopt is not installed"
        )
    return name


class PyomoNLNLP(IpoptLog, CompiledNLP):
    def __init__(self, builder: PyomoBuilder, config: PyomoNLConfig):
        import pyomo.environ as pyo

        self.pyo, self.builder = pyo, builder
        self.solver_name = resolve_solver(config.solver)
        if self.solver_name == "ripopt":
            import pyomo_ripopt  # noqa: F401  (registers 'ripopt' with SolverFactory)
        self._log_dir = Path(tempfile.mkdtemp(prefix="surrogate-nmpc-nl-"))
        # the solver's log and empty options file go with the problem (or at exit), not left in /tmp
        weakref.finalize(self, shutil.rmtree, self._log_dir, ignore_errors=True)
        self.set_ipopt_config(config)
        contents = ModelContents(builder.model, builder.builder_variable_data())
        self.n_variables, self.n_constraints = len(contents.variables), contents.n_rows

    def set_ipopt_config(self, config: PyomoNLConfig) -> None:
        """Solve with these options from now on, held by a new Pyomo solver. The ipopt executable,
        which runs in the working folder, is pointed at an empty options file in this problem's own
        temporary folder, so that an ipopt.opt of the working folder is not read."""
        self.config = config
        self.solver = self.pyo.SolverFactory(self.solver_name)
        self.options = {
            k: v
            for k, v in self.ipopt_options().items()
            if not (self.solver_name == "ripopt" and k in _RIPOPT_UNKNOWN)
        }
        if self.solver_name == "ipopt":
            empty = self._log_dir / "no-options.opt"
            empty.touch()
            self.options["option_file_name"] = str(empty)
            spaced = [f"{k} = {v!r}" for k, v in self.options.items() if isinstance(v, str) and " " in v]
            if spaced:  # the run folder's path, say: its command line would read the rest as options
                raise ConfigError(
                    f"backend 'pyomo-nl': the ipopt executable cannot take {spaced[0]} (a path with a space)"
                )
        for key, value in self.options.items():
            self.solver.options[key] = value

    def solve(self, parameters, initial):
        pyo = self.pyo
        self.builder.set_parameters(parameters)
        self.builder.set_initial(initial)
        log = self._log_dir / "solver.log"
        start = time.perf_counter()
        results = self.solver.solve(
            self.builder.model, load_solutions=False, logfile=str(log), symbolic_solver_labels=False
        )
        elapsed = time.perf_counter() - start
        tc = results.solver.termination_condition
        status = pyomo_status(tc)
        if len(results.solution) > 0:
            self.builder.model.solutions.load_from(results)
        text = log.read_text(errors="replace") if log.exists() else ""
        iterations = next((int(m.group(1)) for rx in _ITERATIONS for m in [rx.search(text)] if m), None)
        values = self.builder.read_values()
        objective = float(pyo.value(self.builder.model.objective)) if status.success else float("nan")
        return SolveResult(
            status=status,
            values=values,
            objective=objective,
            iterations=iterations,
            solve_time_s=elapsed,
            message=str(results.solver.message or tc),
        )

    def solver_info(self):
        version = self.solver.version()
        return {
            "solver": f"{self.solver_name} (Pyomo nl-file interface)",
            "solver_version": ".".join(map(str, version)) if version else "unknown",
            "ipopt_options": self.options,
            "note": "timing includes writing the .nl file and reading the .sol file",
        }


class PyomoNLBackend(AlgebraicNLPBackend):
    NAME = "pyomo-nl"
    DESCRIPTION = (
        "Pyomo's SolverFactory nl-file path: ipopt executable if present, else ripopt (pyomo-ripopt)"
    )
    Config = PyomoNLConfig
    PROVIDES = AlgebraicNLPBackend.PROVIDES | frozenset({"pyomo"})

    @classmethod
    def available(cls) -> Availability:
        base = modules_available("pyomo", hint="pip install pyomo")
        if not base:
            return base
        if shutil.which("ipopt") or _ripopt_available():
            return Availability(True)
        return Availability(
            False, "needs an nl-file solver: an ipopt executable on PATH, or `pip install pyomo-ripopt`"
        )

    def __init__(self, config=None):
        super().__init__(config)
        if resolve_solver(self.config.solver) == "ripopt":
            defaults = type(self.config).model_fields
            changed = [
                f
                for f in ("linear_solver", "mumps_ordering")
                if getattr(self.config, f) != defaults[f].default
            ]
            if changed:
                raise ConfigError(
                    f"backend 'pyomo-nl': ripopt has no {' or '.join(changed)} (Ipopt's options, not passed to it); "
                    "leave them at their defaults, or use solver = 'ipopt' with an ipopt executable on PATH"
                )

    def new_builder(self):
        return PyomoBuilder()

    def compile(self, builder):
        return PyomoNLNLP(builder, self.config)
