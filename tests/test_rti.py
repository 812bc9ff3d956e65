"""casadi-rti: one Gauss–Newton SQP iteration per closed-loop step from the shifted previous solution;
its closed loop's cost stays near the full solves', and iterated to convergence it is their optimum."""

import numpy as np
import pytest
from conftest import read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.status import SolveStatus
from surrogate_nmpc.testing import closed_loop_cost, closed_loop_differences

pytest.importorskip("casadi")

B1 = {"prediction_horizon": 20, "control_horizon": 5, "setpoint_changes": [[10, 0.3]]}


def _loop(backend, out, steps, embedding="mechanistic", plant_options=B1, **options):
    experiment = {
        "plant": {"name": "b1", "options": plant_options},
        "embedding": embedding,
        "backend": {"name": backend, "options": options},
        "steps": steps,
    }
    if embedding != "mechanistic":
        experiment["surrogate"] = "pinn"
    loop = build(experiment)
    loop.run(out)
    return loop, read_jsonl(out / "steps.jsonl")


@pytest.mark.parametrize(
    "embedding, qpsol", [("mechanistic", "osqp"), ("efe", "osqp"), ("mechanistic", "hpipm"), ("efe", "hpipm")]
)
def test_real_time_iterations_keep_the_closed_loop_cost_within_two_percent(tmp_path, embedding, qpsol):
    """With hpipm the transcription is written stage by stage (the mechanistic step lifted)."""
    loop, full = _loop("casadi-ipopt", tmp_path / "full", 30, embedding)
    _, rti = _loop("casadi-rti", tmp_path / "rti", 30, embedding, qpsol=qpsol)
    assert rti[0]["iterations"] > 1  # the first solve iterates (to its step tolerance or its limit)
    assert all(r["status"] in ("optimal", "acceptable") for r in rti)
    assert [r["iterations"] for r in rti[1:]] == [1] * 29  # then one QP a step
    assert all(0 < r["qp_time_s"] <= r["solve_time_s"] for r in rti)
    assert all(r["full_solve_gap"] is None for r in rti)  # not asked for
    reference = closed_loop_cost(loop.plant, full)
    assert abs(closed_loop_cost(loop.plant, rti) - reference) <= 0.02 * reference
    assert abs(rti[-1]["y"][0] - 0.3) < 0.02  # and it reaches the new setpoint


def test_iterated_to_convergence_it_is_the_full_solves_closed_loop(tmp_path):
    """With exact QPs (qrqp) and enough iterations a step, the SQP reaches Ipopt's optimum."""
    short = {**B1, "prediction_horizon": 10, "control_horizon": 3, "setpoint_changes": [[2, 0.3]]}
    loop, full = _loop("casadi-ipopt", tmp_path / "full", 4, plant_options=short, tol=1e-10)
    _, rti = _loop(
        "casadi-rti", tmp_path / "rti", 4, plant_options=short, qpsol="qrqp", iterations_per_step=50
    )
    assert all(r["status"] == "optimal" for r in rti)
    du, dy = closed_loop_differences(loop.plant, rti, full)
    assert du < 1e-6 and dy < 1e-6, (du, dy)


def test_a_step_starts_from_the_plan_it_is_given(tmp_path):
    """From the converged plan of the same measurement, the next real-time iteration barely moves."""
    loop = build({"plant": {"name": "b1", "options": B1}, "backend": "casadi-rti", "steps": 1})
    problem, plant = loop.problem, loop.plant
    x0, u_prev = plant.initial_state(), plant.initial_input()
    setpoint = np.atleast_1d(plant.setpoint(0))
    first, plan = problem.solve(x0, setpoint, u_prev, problem.initial_guess(x0, u_prev))
    again, replan = problem.solve(x0, setpoint, u_prev, plan)
    assert first.status == SolveStatus.OPTIMAL and again.iterations == 1
    assert np.abs(replan.u - plan.u).max() < 1e-3


def test_the_gap_to_the_full_solve_is_recorded_where_asked(tmp_path):
    """`full_solve_gap`: the applied input's distance to the SQP iterated to convergence, as a share of
    the input range: none where the step itself converged, some at the setpoint change (one QP from
    the shifted plan cannot reach the new optimum), and back near none once the loop has settled."""
    short = {**B1, "setpoint_changes": [[3, 0.3]]}
    _, rti = _loop(
        "casadi-rti", tmp_path / "rti", 12, plant_options=short, qpsol="hpipm", full_solve_gap=True
    )
    gaps = [r["full_solve_gap"] for r in rti]
    assert rti[0]["status"] == "optimal" and gaps[0] < 1e-9  # the first solve iterated to convergence
    assert all(0 <= g <= 1 for g in gaps)
    assert gaps[3] > 1e-3 and gaps[3] == max(gaps)
    assert gaps[-1] < 0.1 * gaps[3]
    _, lone = _loop("casadi-rti", tmp_path / "lone", 12, plant_options=short, qpsol="hpipm")
    du, dy = closed_loop_differences(build({"plant": "b1"}).plant, rti, lone)
    assert du < 1e-9 and dy < 1e-9  # asking for the gap does not change the loop
