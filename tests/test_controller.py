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


def test_a_setpoint_outside_the_output_bounds_is_refused_in_one_line():
    ctrl = Controller(b1())
    with pytest.raises(ControllerInputError, match=r"setpoint: C_out = 1.5 is outside its bounds \[0.1, 1\]"):
        ctrl.step(ctrl.plant.initial_state(), [1.5])
    assert ctrl.k == 0 and ctrl.last is None


@pytest.mark.parametrize("k", [-5, 2.5, True, "3"])
def test_reset_takes_only_a_step_count(k):
    ctrl = Controller(b1())
    with pytest.raises(
        ControllerInputError, match=f"k: expected a step count, a whole number >= 0, got {k!r}$"
    ):
        ctrl.reset(k=k)
    ctrl.reset(k=np.int64(3))
    assert ctrl.k == 3


def test_a_step_while_another_runs_on_the_same_controller_is_refused_and_leaves_it_usable():
    import threading

    from surrogate_nmpc import ControllerInUseError

    ctrl = Controller(b1())
    x = ctrl.plant.initial_state()
    solve, inside, release = ctrl.problem.solve, threading.Event(), threading.Event()

    def held_solve(*args):  # the first step waits inside its solve until the test lets it go
        inside.set()
        release.wait()
        return solve(*args)

    ctrl.problem.solve = held_solve
    first = threading.Thread(target=ctrl.step, args=(x,))
    first.start()
    inside.wait()
    try:
        for call in (lambda: ctrl.step(x), lambda: ctrl.reset()):
            with pytest.raises(
                ControllerInUseError, match=r"^Controller\.(step|reset) is not reentrant: "
            ) as info:
                call()
            assert "\n" not in str(info.value) and "one controller per thread" in str(info.value)
    finally:
        release.set()
        first.join()
    ctrl.problem.solve = solve
    assert ctrl.k == 1 and ctrl.last.status.success
    assert ctrl.step(x).shape == (2,) and ctrl.k == 2  # free again once the first step returned


THREADS = """
import json, threading
import numpy as np
from surrogate_nmpc import Controller, ControllerInUseError
ctrl = Controller({"plant": {"name": "b1", "options": {"prediction_horizon": 5, "control_horizon": 3}}})
x = ctrl.plant.initial_state()
results = [[], []]
def loop(i):
    for _ in range(4):
        try:
            results[i].append(ctrl.step(x).tolist())
        except ControllerInUseError as exc:
            results[i].append(str(exc))
threads = [threading.Thread(target=loop, args=(i,)) for i in range(2)]
for t in threads: t.start()
for t in threads: t.join()
print(json.dumps({"results": results, "k": ctrl.k, "bounds": [b.tolist() for b in ctrl.plant.input_bounds()]}))
"""


def test_two_threads_stepping_one_controller_get_inputs_or_a_clear_error_and_no_crash():
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", THREADS], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]  # it used to die with SIGSEGV or heap corruption
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    lo, hi = out["bounds"]
    inputs = [r for rs in out["results"] for r in rs if isinstance(r, list)]
    errors = [r for rs in out["results"] for r in rs if isinstance(r, str)]
    assert all(len(u) == 2 and all(a <= v <= b for v, a, b in zip(u, lo, hi)) for u in inputs)
    assert all(e.startswith("Controller.step is not reentrant: ") for e in errors)
    assert len(inputs) == out["k"] >= 1 and len(inputs) + len(errors) == 8


def test_the_controller_takes_a_plant_name_as_its_default_combination():
    ctrl = Controller("b1")
    resolved = ctrl.experiment.resolved
    assert ctrl.plant.config == ctrl.plant.Config()  # the plant's default options
    assert [resolved[kind]["name"] for kind in ("plant", "embedding", "transcriber")] == [
        "b1",
        "mechanistic",
        "direct",
    ]
    with pytest.raises(
        surrogate_nmpc.ConfigError,
        match="expected an ExperimentConfig, a dict shaped like one or a plant's name such as 'b1', got int",
    ):
        Controller(42)
    with pytest.raises(
        surrogate_nmpc.ConfigError, match="fail_on_solve_error: expected true or false, got 'yes'"
    ):
        Controller("b1", fail_on_solve_error="yes")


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
    private = [n for n in vars(surrogate_nmpc) if n.startswith("_") and not n.startswith("__")]
    assert private == []  # the package exports what __all__ says, no helper of its modules


def test_a_controller_of_an_assembled_experiment_takes_nothing_beside_it(registry):
    from surrogate_nmpc.controller import assemble_experiment

    experiment = assemble_experiment({"plant": "b1"}, registry)
    assert Controller(experiment).experiment is experiment
    with pytest.raises(surrogate_nmpc.ConfigError, match="assembled Experiment carries"):
        Controller(experiment, fail_on_solve_error=True)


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
