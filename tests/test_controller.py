"""Issue 18: the controller as a public API — one NMPC step from a measured state, in the user's own loop."""

import numpy as np
import pytest
from conftest import assert_loads_no_heavy_library, needs, read_jsonl

import surrogate_nmpc
from surrogate_nmpc import Controller, ControllerInputError, SolveError, SolveStatus, build

SHORT = {"prediction_horizon": 5, "control_horizon": 3}


def b1(**more):
    return {"plant": {"name": "b1", "options": SHORT}, "backend": "casadi-ipopt", "steps": 4, **more}


def by_hand(config, n_steps):
    """The controller stepped against the plant's own simulator, as a user's loop would."""
    ctrl = Controller(config)
    plant = ctrl.plant
    x, xs, us = plant.initial_state(), [], []
    for _ in range(n_steps):
        u = ctrl.step(x)
        xs.append(x)
        us.append(u)
        x = plant.simulate(x, u)
    return ctrl, np.array(xs), np.array(us), x


@pytest.mark.parametrize(
    "config",
    [
        pytest.param(b1(), id="b1-mechanistic-casadi-ipopt"),
        pytest.param(
            b1(embedding="efe", surrogate="pinn"),
            id="b1-efe-pinn",
            marks=needs("torch", "safetensors"),
        ),
    ],
)
def test_stepping_the_controller_by_hand_gives_the_trajectory_of_run(tmp_path, config):
    summary = build(config).run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    ctrl, xs, us, final = by_hand(config, len(steps))
    np.testing.assert_allclose(xs, [s["x"] for s in steps], rtol=0, atol=1e-10)
    np.testing.assert_allclose(us, [s["u"] for s in steps], rtol=0, atol=1e-10)
    np.testing.assert_allclose(final, summary["final_state"], rtol=0, atol=1e-10)
    assert [s["status"] for s in steps] == ["optimal"] * 4 and ctrl.last.status is SolveStatus.OPTIMAL


def test_the_step_returns_the_input_and_keeps_the_plan_and_the_solve_record():
    ctrl = Controller(b1())
    plant = ctrl.plant
    assert ctrl.plan is None and ctrl.last is None and ctrl.k == 0
    u = ctrl.step(plant.initial_state().ravel(), setpoint=[0.4])  # a flat state is read as (fields, nodes)
    lo, hi = plant.input_bounds()
    assert u.shape == (plant.n_inputs,) and np.all(u >= lo) and np.all(u <= hi)
    plan, last = ctrl.plan, ctrl.last
    assert plan.u.shape == (3, plant.n_inputs) and plan.x.shape == (6, *plant.state_shape)
    assert plan.y.shape == (6, plant.n_outputs)
    np.testing.assert_allclose(plan.u[0], u, atol=1e-12)
    np.testing.assert_allclose(plan.x[0], plant.initial_state(), atol=1e-9)
    np.testing.assert_allclose(plan.y[:, 0], plan.x[:, 0, -1])  # b1's output: C at the outlet node
    assert last.status is SolveStatus.OPTIMAL and last.iterations > 0 and last.solve_time_s > 0
    assert np.isfinite(last.objective) and last.message is None and last.fallback is None and last.k == 0
    assert ctrl.k == 1 and np.array_equal(ctrl.u_previous, u)
    ctrl.reset()
    assert ctrl.plan is None and ctrl.last is None and ctrl.k == 0
    np.testing.assert_allclose(ctrl.step(plant.initial_state(), setpoint=[0.4]), u, atol=1e-10)


def test_a_failed_solve_falls_back_or_raises_as_asked():
    failing = b1(backend={"name": "casadi-ipopt", "options": {"max_iter": 1}})
    ctrl = Controller(failing)
    x = ctrl.plant.initial_state()
    u = ctrl.step(x)
    assert ctrl.last.status is SolveStatus.MAX_ITERATIONS and ctrl.last.fallback == "held last input"
    assert ctrl.last.message == "Maximum_Iterations_Exceeded" and u.tolist() == [0.5, 0.5]
    assert ctrl.plan is None
    strict = Controller(failing, fail_on_solve_error=True)
    with pytest.raises(SolveError, match="step 0: solve failed with status max_iterations"):
        strict.step(x)
    assert strict.last.status is SolveStatus.MAX_ITERATIONS and strict.k == 0


@pytest.mark.parametrize(
    "state, setpoint, message",
    [
        (
            np.zeros(9),
            None,
            r"x_measured: expected a state of shape \(1, 10\) \(or 10 values\) for plant 'b1', got shape \(9,\)",
        ),
        (np.zeros((10, 1)), None, r"x_measured: expected a state of shape \(1, 10\).*got shape \(10, 1\)"),
        ("warm", None, r"x_measured: expected a state of shape \(1, 10\).*got str"),
        (
            np.r_[np.ones(3), np.nan, np.ones(6)],
            None,
            r"x_measured: expected finite values, got nan for C at node 3$",
        ),
        (np.full(10, np.inf), None, r"expected finite values, got inf for C at node 0 \(and 9 more\)"),
        (None, [0.4, 0.3], r"setpoint: expected 1 value \(C_out\), got shape \(2,\)"),
        (None, [np.nan], r"setpoint: expected finite outputs, got \[nan\]"),
    ],
)
def test_a_bad_state_or_setpoint_is_refused_in_one_line_naming_what_was_expected(state, setpoint, message):
    ctrl = Controller(b1())
    state = ctrl.plant.initial_state() if state is None else state
    with pytest.raises(ControllerInputError, match=message) as info:
        ctrl.step(state, setpoint)
    assert "\n" not in str(info.value) and isinstance(info.value, ValueError)
    assert ctrl.k == 0 and ctrl.last is None  # nothing was solved


def test_the_controller_takes_a_config_as_build_does():
    from surrogate_nmpc.plants.pfr import IsothermalPFRPlant

    plant = IsothermalPFRPlant(IsothermalPFRPlant.Config(**SHORT))
    ctrl = Controller({"plant": plant, "steps": 2})
    assert ctrl.plant is plant and ctrl.experiment.resolved["plant"]["options"]["prediction_horizon"] == 5
    config = surrogate_nmpc.ExperimentConfig.model_validate(b1())
    assert Controller(config).problem.n_variables == Controller(b1()).problem.n_variables
    with pytest.raises(surrogate_nmpc.ConfigError, match="plant.options.horizon: unknown option"):
        Controller({"plant": {"name": "b1", "options": {"horizon": 3}}})


def test_the_public_names_are_exported_documented_and_typed():
    from pathlib import Path

    for name in (
        "Controller", "ClosedLoop", "build", "run", "Plant", "Surrogate", "Embedding", "NLPBackend",
        "Transcriber", "ExperimentConfig", "ComponentConfig", "PlantConfig", "hookimpl", "from_torch",
        "SurrogateNMPCError", "ConfigError", "SolveError", "ControllerInputError",
    ):  # fmt: skip
        assert name in surrogate_nmpc.__all__, name
    for name in set(surrogate_nmpc.__all__) - {"__version__"}:
        assert (getattr(surrogate_nmpc, name).__doc__ or "").strip(), name
    for name in ("step", "reset", "__init__"):
        assert getattr(Controller, name).__annotations__, name
    assert Controller.step.__doc__ and surrogate_nmpc.ClosedLoop.run.__doc__
    assert (Path(surrogate_nmpc.__file__).parent / "py.typed").is_file()


def test_importing_the_library_loads_no_heavy_library():
    assert_loads_no_heavy_library("import surrogate_nmpc; from surrogate_nmpc import Controller, from_torch")


def test_the_snippets_of_docs_api_run():
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / "docs" / "api.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 2
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), {})
