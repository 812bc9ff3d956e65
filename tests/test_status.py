"""One status vocabulary: enums whose values are the JSON strings records have always held, and the
single mapping from each solver's codes."""

import json

import pytest

from surrogate_nmpc.records.run_folder import describe_run
from surrogate_nmpc.status import (
    CaseState,
    RunEnd,
    SolveStatus,
    TrainingEnd,
    ipopt_status,
    ipopt_status_name,
    pyomo_status,
    run_end,
    slsqp_status,
)


def test_members_are_the_strings_records_hold_and_print_as_them():
    assert [s.value for s in SolveStatus] == [
        "optimal",
        "acceptable",
        "max_iterations",
        "time_limit",
        "infeasible",
        "error",
    ]
    assert [e.value for e in RunEnd] == ["running", "completed", "time limit", "interrupted", "failed"]
    assert {c.value for c in CaseState} == {
        "completed",
        "failed",
        "crashed",
        "time limit",
        "memory limit",
        "interrupted",
        "unavailable",
        "not applicable",
        "not run",
    }
    assert json.dumps({"state": CaseState.MEMORY_LIMIT}) == '{"state": "memory limit"}'
    assert f"{RunEnd.TIME_LIMIT}" == "time limit" and str(SolveStatus.OPTIMAL) == "optimal"
    assert [c for c in CaseState if c.is_problem] == [CaseState.FAILED, CaseState.CRASHED]
    assert [e.value for e in TrainingEnd] == ["completed", "interrupted", "non-finite loss", "time limit"]


def test_a_failed_summary_is_described_with_its_reason(tmp_path):
    (tmp_path / "summary.json").write_text(
        json.dumps({"completed": "failed", "failure": "step 0: no", "config": {"plant": {"name": "b1"}}})
    )
    assert describe_run(tmp_path) == "b1, 0 steps, failed: step 0: no"


def test_a_run_end_is_read_from_its_summary():
    assert run_end({"completed": "failed", "failure": "step 2: boom"}) == (RunEnd.FAILED, "step 2: boom")
    assert run_end({"completed": "time limit"}) == (RunEnd.TIME_LIMIT, "")
    assert run_end({}) == (None, "") and run_end({"completed": "exploded"}) == (None, "")
    assert run_end({"completed": "failed: step 2: boom"}) == (None, "")  # no version wrote the reason there


@pytest.mark.parametrize(
    "given, name, status",
    [
        (0, "Solve_Succeeded", SolveStatus.OPTIMAL),
        ("Solve_Succeeded", "Solve_Succeeded", SolveStatus.OPTIMAL),
        (1, "Solved_To_Acceptable_Level", SolveStatus.ACCEPTABLE),
        (-1, "Maximum_Iterations_Exceeded", SolveStatus.MAX_ITERATIONS),
        (-4, "Maximum_CpuTime_Exceeded", SolveStatus.TIME_LIMIT),
        ("Maximum_WallTime_Exceeded", "Maximum_WallTime_Exceeded", SolveStatus.TIME_LIMIT),
        (2, "Infeasible_Problem_Detected", SolveStatus.INFEASIBLE),
        (-12, "Invalid_Option", SolveStatus.ERROR),
        (-2, "Restoration_Failed", SolveStatus.ERROR),
        (77, "77", SolveStatus.ERROR),
    ],
)
def test_ipopt_codes_and_names_map_once(given, name, status):
    assert ipopt_status_name(given) == name and ipopt_status(given) is status


def test_slsqp_and_pyomo_codes_map_once():
    assert [slsqp_status(m) for m in (0, 4, 9, 8)] == [
        SolveStatus.OPTIMAL,
        SolveStatus.INFEASIBLE,
        SolveStatus.MAX_ITERATIONS,
        SolveStatus.ERROR,
    ]
    pyo = pytest.importorskip("pyomo.environ")
    tc = pyo.TerminationCondition
    assert [
        pyomo_status(c)
        for c in (tc.optimal, tc.locallyOptimal, tc.maxIterations, tc.maxTimeLimit, tc.infeasible, tc.error)
    ] == [
        SolveStatus.OPTIMAL,
        SolveStatus.OPTIMAL,
        SolveStatus.MAX_ITERATIONS,
        SolveStatus.TIME_LIMIT,
        SolveStatus.INFEASIBLE,
        SolveStatus.ERROR,
    ]
