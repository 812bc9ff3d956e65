"""Closed-loop behaviour: setpoints reached, bounds respected, failures recorded and survived."""

import types

import numpy as np
import pytest
from conftest import read_jsonl, steps_array

from surrogate_nmpc import build, hookimpl
from surrogate_nmpc.backends.casadi_ipopt import CasadiIpoptBackend
from surrogate_nmpc.errors import PlantSimulationError, SolveError
from surrogate_nmpc.interfaces import SolveStatus
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant, NonIsothermalPFRPlant
from surrogate_nmpc.plugins import load_registry


@pytest.mark.slow
def test_benchmark_1_reaches_both_setpoints(tmp_path):
    summary = build({"plant": "b1"}).run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert len(steps) == 100 and summary["n_failed"] == 0
    assert all(s["status"] == "optimal" for s in steps)
    y = steps_array(steps, "y")[:, 0]
    assert abs(y[49] - 0.4) < 0.005 and abs(y[99] - 0.3) < 0.005
    u = steps_array(steps, "u")
    lo, hi = IsothermalPFRPlant().input_bounds()
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    assert summary["n_variables"] == 430 and summary["n_constraints"] == 410


@pytest.mark.slow
def test_benchmark_2_tracks_temperature_and_concentration(tmp_path):
    summary = build({"plant": "b2"}).run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert len(steps) == 150 and summary["n_failed"] == 0
    y = steps_array(steps, "y")
    assert abs(y[99, 1] - 312.0) < 0.5
    assert abs(y[149, 0] - 0.760) < 0.01
    x = np.array([s["x"] for s in steps])
    lo, hi = NonIsothermalPFRPlant().state_bounds()
    assert np.all(x >= lo - 1e-6) and np.all(x <= hi + 1e-6)


def test_records_have_the_documented_keys(tmp_path):
    summary = build({"plant": "b1", "steps": 3}).run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert len(steps) == 3
    for key in ("k", "t", "setpoint", "x", "y", "u", "solve_time_s", "iterations", "status"):
        assert key in steps[0]
    assert steps[0]["x"] == IsothermalPFRPlant().initial_state().tolist()
    assert steps[1]["t"] == pytest.approx(0.1)
    for key in (
        "config",
        "n_variables",
        "n_constraints",
        "build_time_s",
        "solve_time_first_s",
        "solve_time_avg_s",
        "solve_time_median_s",
        "n_steps",
        "n_failed",
        "ise",
    ):
        assert key in summary
    assert summary["config"]["backend"]["options"]["linear_solver"] == "mumps"
    assert summary["completed"] == "completed"
    assert set(summary["ise"]) == {"C_out"}


class FlakyNLP:
    """Wraps a compiled NLP so that its third solve reports an error."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0
        self.n_variables, self.n_constraints = inner.n_variables, inner.n_constraints

    def solve(self, parameters, initial):
        self.calls += 1
        result = self.inner.solve(parameters, initial)
        if self.calls == 3:
            result.status = SolveStatus.ERROR
            result.values = {k: np.full_like(v, np.nan) for k, v in result.values.items()}
        return result

    def solver_info(self):
        return self.inner.solver_info()


class FlakyBackend(CasadiIpoptBackend):
    NAME = "flaky"

    def compile(self, builder):
        return FlakyNLP(super().compile(builder))


class NaNPlant(IsothermalPFRPlant):
    NAME = "b1-nan"

    def simulate(self, x, u):
        self.calls = getattr(self, "calls", 0) + 1
        return super().simulate(x, u) * (np.nan if self.calls == 3 else 1.0)


@pytest.fixture(scope="module")
def test_registry():
    plugin = types.ModuleType("test_components")
    plugin.surrogate_nmpc_register_backends = hookimpl(lambda: [FlakyBackend])
    plugin.surrogate_nmpc_register_plants = hookimpl(lambda: [NaNPlant])
    return load_registry(extra_plugins=[plugin], autoload=False)


def test_failed_solve_falls_back_to_the_shifted_plan_and_carries_on(tmp_path, test_registry):
    loop = build({"plant": "b1", "backend": "flaky", "steps": 6}, test_registry)
    summary = loop.run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert len(steps) == 6 and summary["n_failed"] == 1
    assert steps[2]["status"] == "error" and steps[2]["fallback"] == "previous plan shifted"
    assert all(np.isfinite(steps[2]["u"]))
    assert all(s["status"] == "optimal" for i, s in enumerate(steps) if i != 2)


def test_failed_solve_without_any_plan_holds_the_last_input(tmp_path):
    loop = build({"plant": "b1", "steps": 3, "backend": {"name": "casadi-ipopt", "options": {"max_iter": 1}}})
    loop.run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert [s["status"] for s in steps] == ["max_iterations"] * 3
    assert all(s["fallback"] == "held last input" and s["u"] == [0.5, 0.5] for s in steps)
    # a reader of the records learns why each solve failed, and how far it got
    assert all(s["message"] == "Maximum_Iterations_Exceeded" and s["iterations"] == 1 for s in steps)


def test_fail_on_solve_error_stops_and_keeps_the_records(tmp_path, test_registry):
    loop = build({"plant": "b1", "backend": "flaky", "steps": 6, "fail_on_solve_error": True}, test_registry)
    with pytest.raises(SolveError, match="step 2"):
        loop.run(tmp_path)
    assert len(read_jsonl(tmp_path / "steps.jsonl")) == 2


def test_non_finite_plant_state_stops_with_a_clear_error(tmp_path, test_registry):
    import json

    loop = build({"plant": "b1-nan", "steps": 6}, test_registry)
    with pytest.raises(PlantSimulationError, match="step 2: the plant state became non-finite"):
        loop.run(tmp_path)
    assert len(read_jsonl(tmp_path / "steps.jsonl")) == 3
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert (
        summary["completed"] == "failed"
        and summary["failure"].startswith("step 2")
        and summary["n_steps"] == 3
    )


def test_the_problem_is_built_once_and_warm_started_from_the_shifted_solution(tmp_path, monkeypatch):
    loop = build({"plant": "b1", "steps": 4})
    compiled = loop.problem.nlp
    calls = []
    original = compiled.solve

    def spy(parameters, initial):
        result = original(parameters, initial)
        calls.append(({k: np.copy(v) for k, v in initial.items()}, result))
        return result

    monkeypatch.setattr(compiled, "solve", spy)
    loop.run(tmp_path)
    assert loop.problem.nlp is compiled and len(calls) == 4
    for (_, previous), (initial, _) in zip(calls, calls[1:]):
        np.testing.assert_allclose(initial["u"][:-1], previous.values["u"][1:], atol=1e-12)
        np.testing.assert_allclose(initial["x"][1:-1], previous.values["x"][2:], atol=1e-12)


def test_interrupted_run_keeps_its_steps_and_says_so(tmp_path):
    import json

    def interrupt(step):
        if step.k == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build({"plant": "b1", "steps": 10}).run(tmp_path, on_step=interrupt)
    assert len(read_jsonl(tmp_path / "steps.jsonl")) == 3
    assert json.loads((tmp_path / "summary.json").read_text())["completed"] == "interrupted"


def test_the_summary_records_the_state_after_the_last_step(tmp_path):
    """Issue 17: steps.jsonl holds each step's state at its start, so the last state was nowhere."""
    summary = build({"plant": "b1", "steps": 3}).run(tmp_path)
    last = read_jsonl(tmp_path / "steps.jsonl")[-1]
    plant = IsothermalPFRPlant()
    expected = plant.simulate(np.asarray(last["x"]), np.asarray(last["u"]))
    np.testing.assert_allclose(summary["final_state"], expected, rtol=0, atol=1e-12)
    assert summary["final_t"] == pytest.approx(3 * plant.config.dt)
    # resumed with no step left to make, the final state is the same
    again = build({"plant": "b1", "steps": 3}).run(tmp_path, resume=True)
    np.testing.assert_allclose(again["final_state"], expected, rtol=0, atol=1e-12)


def test_the_shooting_backends_summary_names_its_solver(tmp_path):
    summary = build({"plant": "b1", "steps": 1, "transcriber": "shooting", "backend": "scipy-slsqp"}).run(
        tmp_path
    )
    import scipy

    assert (
        summary["solver"]["solver"].startswith("SLSQP")
        and summary["solver"]["scipy_version"] == scipy.__version__
    )
    assert summary["solver"]["options"]["maxiter"] == 100


def test_an_output_with_weight_zero_is_monitored_not_tracked(tmp_path):
    """Issue 17: a monitored output (weight 0) got an ISE and a setpoint line, read as failed tracking."""
    summary = build({"plant": {"name": "b2", "options": {"weight_t_out": 0}}, "steps": 2}).run(tmp_path)
    assert set(summary["ise"]) == {"C_out"} and summary["monitored_outputs"] == ["T_out"]
    assert summary["plant"]["monitored_outputs"] == ["T_out"] and summary["plant"]["output_weights"][1] == 0
