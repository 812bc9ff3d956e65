"""Ipopt settings shared by every Ipopt backend, so timings compare like with like."""

from __future__ import annotations

import ctypes
import functools
import json
import os
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from contextlib import contextmanager, redirect_stdout
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar, Literal, get_args

from pydantic import Field, field_validator
from pydantic_core import PydanticCustomError

from ..errors import ConfigError
from ..interfaces.component import ComponentConfig
from .option_passthrough import IPOPT_LOG, IPOPT_PASSED, NO_OPTIONS_FILE, refused_option

#: MUMPS ICNTL(7) codes by name
MUMPS_ORDERINGS = {"amd": 0, "amf": 2, "scotch": 3, "pord": 4, "metis": 5, "qamd": 6, "auto": 7}


LinearSolver = Literal["mumps", "ma27", "ma57", "ma77", "ma86", "ma97", "pardiso", "spral"]


class IpoptConfig(ComponentConfig):
    # an infinite tolerance or time limit passes Ipopt's checks and the summary would record null
    tol: float = Field(1e-8, gt=0, allow_inf_nan=False, description="Ipopt `tol`")
    acceptable_tol: float = Field(1e-6, gt=0, allow_inf_nan=False)
    max_iter: int = Field(3000, gt=0)
    linear_solver: LinearSolver = Field("mumps", description="checked at build against those this Ipopt has")
    mumps_ordering: Literal["auto", "amd", "amf", "scotch", "pord", "metis", "qamd"] = Field(
        "auto",
        description="MUMPS fill-reducing ordering (Ipopt `mumps_pivot_order`); qamd suits the dense "
        "per-step blocks of EFE, auto the sparse mechanistic problems",
    )
    print_level: int = Field(0, ge=0, le=12)
    max_wall_time: float | None = Field(None, gt=0, allow_inf_nan=False, description="s; None = no limit")
    options: dict[str, int | float | str] = Field(
        default_factory=dict,
        description="further Ipopt options, passed through unchanged: those of "
        "backends.option_passthrough (none names a file or a library)",
    )

    #: the option names `options` may hold (`option_passthrough`)
    PASSED_OPTIONS: ClassVar[frozenset[str]] = IPOPT_PASSED

    @field_validator("options")
    @classmethod
    def _only_passed_options(cls, options):
        if problem := refused_option(options, cls.PASSED_OPTIONS):
            raise PydanticCustomError("solver_option", problem)
        return options

    #: the options an embedding's `SOLVER_HINTS` may set (the user's options win)
    HINTED_OPTIONS: ClassVar[frozenset[str]] = frozenset({"linear_solver", "mumps_ordering"})

    @classmethod
    def defaults_for(cls, hints):
        return {name: value for name, value in hints.items() if name in cls.HINTED_OPTIONS}

    def linear_solver_used(self) -> str:
        """The linear solver (and MUMPS ordering) Ipopt is given, in words, for the run summary:
        `options` counts, as it does for Ipopt."""
        options = self.ipopt_options()
        if options["linear_solver"] != "mumps":
            return str(options["linear_solver"])
        names = {code: name for name, code in MUMPS_ORDERINGS.items()}
        ordering = names.get(options.get("mumps_pivot_order", MUMPS_ORDERINGS["auto"]), "user")
        return f"mumps {ordering}" + (" (MUMPS chooses)" if ordering == "auto" else "")

    def ipopt_options(self, log_folder: Path | None = None) -> dict[str, int | float | str]:
        """The options as Ipopt names them. No options file is read (`option_file_name`); the log
        that `file_print_level` asks for goes to `IPOPT_LOG` in `log_folder` (none without one)."""
        if problem := refused_option(self.options, self.PASSED_OPTIONS):  # a copy made unvalidated
            raise ConfigError(f"backend options: {problem}")
        opts: dict[str, int | float | str] = {
            "tol": self.tol,
            "acceptable_tol": self.acceptable_tol,
            "max_iter": self.max_iter,
            "linear_solver": self.linear_solver,
            "print_level": self.print_level,
            "sb": "yes",
        }
        if self.mumps_ordering != "auto":
            opts["mumps_pivot_order"] = MUMPS_ORDERINGS[self.mumps_ordering]
        if self.max_wall_time is not None:
            opts["max_wall_time"] = self.max_wall_time
        opts.update(self.options)
        opts.update(NO_OPTIONS_FILE)
        if "file_print_level" in self.options and log_folder is not None:
            opts["output_file"] = str(Path(log_folder) / IPOPT_LOG)
        return opts


class IpoptLog:
    """What an Ipopt NLP does with its run folder (`CompiledNLP.log_into`): keeps it for the log
    file, and makes its solver anew (`set_ipopt_config`) where the options ask for one."""

    config: IpoptConfig
    log_folder: Path | None = None
    set_ipopt_config: Callable[[Any], None]  # each Ipopt NLP's own (`CompiledNLP.set_ipopt_config`)

    def ipopt_options(self) -> dict[str, int | float | str]:
        """The options this NLP hands its Ipopt, its log file in the run folder."""
        return self.config.ipopt_options(self.log_folder)

    def log_into(self, folder) -> None:
        self.log_folder = Path(folder)
        if "file_print_level" in self.config.options:
            self.set_ipopt_config(self.config)


#: statuses with which Ipopt stops before its first iteration: it reported no iteration count
NOT_STARTED = {
    "Invalid_Option",
    "Invalid_Problem_Definition",
    "Not_Enough_Degrees_Of_Freedom",
    "Unrecoverable_Exception",
    "NonIpopt_Exception_Thrown",
    "Insufficient_Memory",
    "Internal_Error",
}


def reported_iterations(status_name: str, count: int | None) -> int | None:
    """The iteration count to record: None where Ipopt never started iterating (its counter is then
    whatever the memory held, e.g. 1383643824) or where none was reported."""
    if status_name in NOT_STARTED or count is None or count < 0:
        return None
    return int(count)


@contextmanager
def captured_stdout():
    """Ipopt writes to the process's file descriptor 1, and CasADi's plugins through Python's
    sys.stdout, whatever that is at the time: catch both. Yields a namespace whose `text` is what was
    written, once the block has ended; every buffer is flushed before the outputs go back (into a
    pipe, C's and Python's hold the text until they fill)."""
    captured = SimpleNamespace(text="")
    with tempfile.TemporaryFile(mode="w+") as capture:
        sys.stdout.flush()
        saved = os.dup(1)
        try:
            os.dup2(capture.fileno(), 1)
            with redirect_stdout(capture):
                yield captured
        finally:
            ctypes.CDLL(None).fflush(None)
            capture.flush()
            os.dup2(saved, 1)
            os.close(saved)
            capture.seek(0)
            captured.text = capture.read()


#: linear solvers that Ipopt loads from its own build; the others (HSL, Pardiso) are loaded at run time,
#: and a missing HSL can crash the process (MA97 does with these wheels), so those are probed apart
BUILT_IN_LINEAR_SOLVERS = ("mumps",)

_PROBE_SCRIPT = """
import importlib, json, sys
module, function = sys.argv[1].split(":")
probe = getattr(importlib.import_module(module), function)
for options in json.loads(sys.argv[2]):
    print("PROBE", json.dumps(probe(options)), flush=True)
"""


#: a probe: what an Ipopt says of a set of options on a one-variable problem (None: it takes them)
Probe = Callable[[dict], str | None]


def _probe_apart(probe: Probe, trials: list[dict]) -> list[str | None]:
    """`probe` of each option set, in child processes (which import it by its module and name): one
    that crashes counts as refused, and the rest are tried in a new child."""
    results: list[str | None] = []
    where = f"{probe.__module__}:{probe.__qualname__}"
    while len(results) < len(trials):
        rest = trials[len(results) :]
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT, where, json.dumps(rest)],
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
        )
        results += [json.loads(line[6:]) for line in proc.stdout.splitlines() if line.startswith("PROBE ")][
            : len(rest)
        ]
        if proc.returncode != 0 and len(results) < len(trials):
            results.append(f"Ipopt crashed trying it (exit status {proc.returncode})")
    return results


@functools.cache
def _probe(probe: Probe, items: tuple) -> str | None:
    """`probe` of the options `items` (sorted pairs), once per process: every controller of a bench
    or a test session builds its backend with the same options."""
    options = dict(items)
    if options.get("linear_solver", "mumps") in BUILT_IN_LINEAR_SOLVERS:
        with captured_stdout():  # Ipopt prints its complaints; the error says them in one line
            return probe(options)
    return _probe_apart(probe, [options])[0]


def available_linear_solvers(probe: Probe) -> list[str]:
    """The linear solvers this Ipopt can load, by trying each on a one-variable problem."""
    names = get_args(LinearSolver)
    return [
        name
        for name, problem in zip(names, _probe_apart(probe, [{"linear_solver": n} for n in names]))
        if problem is None
    ]


#: what SPRAL asks of the OpenMP runtime, read when the process starts it
SPRAL_ENVIRONMENT = {"OMP_CANCELLATION": "TRUE", "OMP_PROC_BIND": "TRUE"}


def spral_environment_missing() -> str:
    """The SPRAL settings this process's environment lacks, as `NAME=VALUE` words ("" if none)."""
    return " and ".join(
        f"{k}={v}" for k, v in SPRAL_ENVIRONMENT.items() if os.environ.get(k, "").upper() != v
    )


def check_ipopt_options(options: dict, probe: Probe, backend: str) -> None:
    """Refuse, before anything is built, options that this Ipopt will not take (an Ipopt backend's
    `preflight`).

    `probe` (a module-level function) solves a one-variable problem with the options and returns Ipopt's
    complaint (an error message, or Invalid_Option) or None. A linear solver this Ipopt cannot load
    (HSL's MA27/57/77/86/97 without the licensed library, say) is named with those it can.
    """
    problem = _probe(probe, tuple(sorted(options.items())))
    if problem is None:
        if options.get("linear_solver") == "spral" and (missing := spral_environment_missing()):
            warnings.warn(
                f"backend {backend!r}: SPRAL wants {missing} set before the process starts", stacklevel=2
            )
        return
    wanted = options.get("linear_solver", "mumps")
    if wanted not in BUILT_IN_LINEAR_SOLVERS and wanted not in (have := available_linear_solvers(probe)):
        raise ConfigError(
            f"backend {backend!r}: linear_solver {wanted!r} is not available in this Ipopt; "
            f"available: {', '.join(have) or 'none'}"
        )
    raise ConfigError(f"backend {backend!r}: Ipopt refused the options: {problem}")
