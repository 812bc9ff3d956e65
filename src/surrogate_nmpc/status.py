"""The library's statuses, one vocabulary: how a solve ended, how a run ended, how a bench case ended,
and the one mapping onto them from each solver's own codes (Ipopt, SciPy's SLSQP, Pyomo).

The members are `str` enums, so records keep the JSON strings they always had; the code compares
members, never strings, and a failure's reason lives in a field of its own.
"""

from __future__ import annotations

import enum


class _Vocabulary(str, enum.Enum):
    """A `str` enum that prints as its value (in f-strings too, on every Python version)."""

    def __str__(self) -> str:
        return self.value


class SolveStatus(_Vocabulary):
    """How one NLP solve ended."""

    OPTIMAL = "optimal"
    """Converged to the requested tolerance."""
    ACCEPTABLE = "acceptable"
    """Converged to the acceptable (looser) tolerance only."""
    MAX_ITERATIONS = "max_iterations"
    """Stopped at the iteration limit."""
    TIME_LIMIT = "time_limit"
    """Stopped at the solver's time limit."""
    INFEASIBLE = "infeasible"
    """The solver found the problem (locally) infeasible."""
    ERROR = "error"
    """Any other end: a failed step computation, an evaluation error, a refused start."""

    @property
    def success(self) -> bool:
        """Whether the solution may be applied to the plant."""
        return self in (SolveStatus.OPTIMAL, SolveStatus.ACCEPTABLE)


class RunEnd(_Vocabulary):
    """How a closed-loop run ended (`summary.json["completed"]`)."""

    RUNNING = "running"
    """Still running, or its process was killed before it could say how it ended."""
    COMPLETED = "completed"
    """Every step it was asked for."""
    TIME_LIMIT = "time limit"
    """Stopped between steps at its deadline; resumable."""
    INTERRUPTED = "interrupted"
    """Stopped by Ctrl-C, SIGTERM or SIGHUP; resumable."""
    FAILED = "failed"
    """Stopped by an error (its reason is `summary.json["failure"]`)."""


def run_end(summary: dict) -> tuple[RunEnd | None, str]:
    """(how a run ended, why it failed) from its summary; None for a summary that does not say."""
    value = summary.get("completed")
    if not isinstance(value, str):
        return None, ""
    try:
        end = RunEnd(value)
    except ValueError:
        return None, ""
    return end, summary.get("failure") or ""


class CaseState(_Vocabulary):
    """How a bench case ended (`bench.json["state"]`)."""

    COMPLETED = "completed"
    """Every step of the case ran."""
    FAILED = "failed"
    """A library error stopped it (bad model file, failed build, failed solve with fail_on_solve_error)."""
    CRASHED = "crashed"
    """Its process died without a library error (a signal, an exit status)."""
    TIME_LIMIT = "time limit"
    """Stopped at its time limit; `--resume` with a larger limit continues it."""
    MEMORY_LIMIT = "memory limit"
    """Stopped when its resident memory passed the limit; `--resume` with a larger limit continues it."""
    INTERRUPTED = "interrupted"
    """The bench was stopped while the case ran; `--resume` continues it."""
    UNAVAILABLE = "unavailable"
    """A component's dependency is missing here; nothing ran."""
    NOT_APPLICABLE = "not applicable"
    """Its parts do not fit this configuration (a surrogate model trained for another grid); decided
    before anything ran, never run, its reason in `message`."""
    NOT_RUN = "not run"
    """No record of it in the bench folder (a report of a bench that did not reach it)."""

    @property
    def is_problem(self) -> bool:
        """A case that did not end as a benchmark case should: the bench exits non-zero."""
        return self in (CaseState.FAILED, CaseState.CRASHED)


class TrainingEnd(_Vocabulary):
    """How a training run ended (a model file's `training.stop_reason`)."""

    COMPLETED = "completed"
    """Every epoch it was asked for."""
    INTERRUPTED = "interrupted"
    """Stopped by Ctrl-C, SIGTERM or SIGHUP; the best model so far and a checkpoint are written."""
    NON_FINITE = "non-finite loss"
    """An epoch's loss was not finite; the best model before it is kept."""
    TIME_LIMIT = "time limit"
    """Stopped after the epoch that passed its time budget; the best model so far and a checkpoint are written."""


#: Ipopt's ApplicationReturnStatus codes (what cyipopt reports as `info["status"]`) by name
IPOPT_RETURN_CODES = {
    0: "Solve_Succeeded",
    1: "Solved_To_Acceptable_Level",
    2: "Infeasible_Problem_Detected",
    3: "Search_Direction_Becomes_Too_Small",
    4: "Diverging_Iterates",
    5: "User_Requested_Stop",
    6: "Feasible_Point_Found",
    -1: "Maximum_Iterations_Exceeded",
    -2: "Restoration_Failed",
    -3: "Error_In_Step_Computation",
    -4: "Maximum_CpuTime_Exceeded",
    -5: "Maximum_WallTime_Exceeded",
    -10: "Not_Enough_Degrees_Of_Freedom",
    -11: "Invalid_Problem_Definition",
    -12: "Invalid_Option",
    -13: "Invalid_Number_Detected",
    -100: "Unrecoverable_Exception",
    -101: "NonIpopt_Exception_Thrown",
    -102: "Insufficient_Memory",
    -199: "Internal_Error",
}

#: Ipopt's return-status names (as CasADi reports them, and IPOPT_RETURN_CODES names them)
_IPOPT_STATUS = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITERATIONS,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
}


def ipopt_status_name(code_or_name: int | str) -> str:
    """Ipopt's name for a return status given by its code (cyipopt) or its name (CasADi)."""
    return (
        IPOPT_RETURN_CODES.get(code_or_name, str(code_or_name))
        if isinstance(code_or_name, int)
        else code_or_name
    )


def ipopt_status(code_or_name: int | str) -> SolveStatus:
    """The library's status for an Ipopt return status."""
    return _IPOPT_STATUS.get(ipopt_status_name(code_or_name), SolveStatus.ERROR)


def fatrop_status(flag: int) -> SolveStatus:
    """The library's status for fatrop's return flag: 0 converged, 1 the iteration limit; any other
    flag (a failed restoration, an exception in the solver: -1) is an error."""
    return {0: SolveStatus.OPTIMAL, 1: SolveStatus.MAX_ITERATIONS}.get(int(flag), SolveStatus.ERROR)


#: SciPy SLSQP exit modes (`OptimizeResult.status`) that are not errors
_SLSQP_STATUS = {0: SolveStatus.OPTIMAL, 4: SolveStatus.INFEASIBLE, 9: SolveStatus.MAX_ITERATIONS}


def slsqp_status(mode: int) -> SolveStatus:
    """The library's status for an SLSQP exit mode (0 success, 4 incompatible constraints, 9 iteration limit)."""
    return _SLSQP_STATUS.get(int(mode), SolveStatus.ERROR)


#: Pyomo's TerminationCondition members, by name (no Pyomo import needed to read them)
_PYOMO_STATUS = {
    "optimal": SolveStatus.OPTIMAL,
    "locallyOptimal": SolveStatus.OPTIMAL,
    "globallyOptimal": SolveStatus.OPTIMAL,
    "maxIterations": SolveStatus.MAX_ITERATIONS,
    "maxTimeLimit": SolveStatus.TIME_LIMIT,
    "infeasible": SolveStatus.INFEASIBLE,
    "locallyInfeasible": SolveStatus.INFEASIBLE,
}


def pyomo_status(termination_condition) -> SolveStatus:
    """The library's status for a Pyomo `TerminationCondition` (or its name)."""
    return _PYOMO_STATUS.get(
        getattr(termination_condition, "name", str(termination_condition)), SolveStatus.ERROR
    )
