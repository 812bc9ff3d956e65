"""The horizon surrogate: one network from x_0 and the control moves to the whole predicted horizon,
trained on the plant's step residual chained over the horizon, entering the NLP through its rollout
(condensed or single shooting, the inputs the only variables)."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.errors import IncompatibleCombinationError, ModelFileError
from surrogate_nmpc.testing import SAME_NLP_TOL, closed_loop_differences

torch = pytest.importorskip("torch")
pytest.importorskip("casadi")

SHORT = {"prediction_horizon": 5, "control_horizon": 2, "setpoint_changes": [[3, 0.3]]}


def _plant(options=SHORT):
    return build({"plant": {"name": "b1", "options": options}, "steps": 1}).plant


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A small horizon network for b1 on a 5-step horizon, trained for a few seconds, and its untrained start."""
    from surrogate_nmpc.surrogates.architecture import HorizonArchitecture
    from surrogate_nmpc.surrogates.training import TrainingConfig, save_training, train

    plant = _plant()
    architecture = HorizonArchitecture(prediction_horizon=5, control_horizon=2, hidden_layers=2, width=32)
    config = TrainingConfig(samples=3000, epochs=25, batch_size=200, lr=3e-3, sampling="level-mix")
    run = train(plant, architecture, config)
    folder = tmp_path_factory.mktemp("horizon")
    paths = save_training(run, "horizon", plant, config, folder)
    return run, paths["metadata"]


def _experiment(model, steps=8, **choices):
    return {
        "plant": {"name": "b1", "options": SHORT},
        "surrogate": {"name": "horizon", "options": {"model": str(model)}},
        "embedding": "efe",
        "steps": steps,
        **choices,
    }


def test_the_horizon_loss_vanishes_on_the_plants_own_trajectory():
    """The loss is the backward-Euler residual of every step of the horizon, each between two
    consecutive states, the inputs held after the moves: the mechanistic trajectory has none."""
    from surrogate_nmpc.surrogates.physics_loss import HorizonLoss
    from surrogate_nmpc.surrogates.validation import mechanistic_trajectories

    plant = _plant()
    generator = torch.Generator().manual_seed(0)
    x0 = torch.as_tensor(np.stack([plant.initial_state()] * 3))
    lo, hi = (torch.as_tensor(b) for b in plant.input_bounds())
    moves = lo + (hi - lo) * torch.rand((3, 2, plant.n_inputs), generator=generator, dtype=torch.float64)
    held = torch.cat([moves, moves[:, -1:].expand(-1, 3, -1)], dim=1)
    exact = mechanistic_trajectories(plant, x0, held)[:, 1:]
    loss = HorizonLoss(plant, 5)
    assert loss(lambda x, m: exact, x0, moves).item() < 1e-20
    # and a trajectory off by a little at one step is seen there
    off = exact.clone()
    off[:, 3] += 1e-3
    assert loss(lambda x, m: off, x0, moves).item() > 1e-9


def test_training_brings_the_horizon_closer_to_the_plants_rollouts(trained):
    """Open-loop rollouts against the mechanistic model, per step: the physics-trained network is far
    closer than the one it started from (which predicts "nothing changes")."""
    from surrogate_nmpc.surrogates.architecture import HorizonArchitecture
    from surrogate_nmpc.surrogates.network import new_network
    from surrogate_nmpc.surrogates.validation import ValidationConfig, validate

    run, _ = trained
    assert run.best["test_loss"] < 0.1 * run.history[0]["test_loss"]
    plant = _plant()
    config = ValidationConfig(samples=200, rollouts=8, warmup=10)

    def report(network):
        return validate(
            plant, lambda x, u: network(x, u[:, None].expand(-1, 2, -1))[:, 0], config, (network, 2)
        )

    start = new_network(
        HorizonArchitecture(prediction_horizon=5, control_horizon=2, hidden_layers=2, width=32),
        plant.state_shape,
        plant.n_inputs,
        run.network.scaling,
    )
    for layer in start.layers:  # the untrained form: zero change from x_0
        torch.nn.init.zeros_(layer.weight)
        torch.nn.init.zeros_(layer.bias)
    trained_report, start_report = report(run.network), report(start)
    assert len(trained_report["rollout_rms_per_step"]["C"]) == 5
    assert trained_report["rollout_rms"]["C"] < 0.5 * start_report["rollout_rms"]["C"]


def test_the_surrogate_reads_its_model_back_and_refuses_other_horizons(trained):
    run, model = trained
    loop = build(_experiment(model, steps=1))
    surrogate, plant = loop.experiment.surrogate, loop.plant
    x0 = np.stack([plant.initial_state()] * 2)
    moves = np.stack([np.stack([plant.initial_input()] * 2)] * 2)
    with torch.no_grad():
        expected = run.network(torch.as_tensor(x0), torch.as_tensor(moves)).numpy()
    assert np.allclose(surrogate.predict_horizon(x0, moves), expected, rtol=0, atol=1e-12)
    assert np.allclose(surrogate.predict(x0, moves[:, 0]), expected[:, 0], rtol=0, atol=1e-12)
    other = {**SHORT, "prediction_horizon": 6}
    with pytest.raises(
        ModelFileError, match="trained for prediction_horizon = 5, control_horizon = 2, not 6, 2"
    ):
        build({**_experiment(model, steps=1), "plant": {"name": "b1", "options": other}})
    assert "not 6, 2" in loop.experiment.surrogate.misfit(_plant(other))


def test_the_direct_transcription_is_refused_and_condensed_is_the_default(trained):
    _, model = trained
    with pytest.raises(
        IncompatibleCombinationError, match="needs rollout-transcription.*transcriber: condensed"
    ):
        build(_experiment(model, transcriber="direct"))
    loop = build(_experiment(model))
    assert loop.experiment.transcriber.NAME == "condensed"
    assert loop.experiment.resolved["transcriber"]["name"] == "condensed"


def test_the_rollouts_move_sensitivities_match_finite_differences(trained):
    from surrogate_nmpc.embeddings.horizon_rollout import HorizonRollout

    run, _ = trained
    plant = _plant()
    rollout = HorizonRollout(run.network)
    x0 = plant.initial_state()
    rng = np.random.default_rng(1)
    lo, hi = plant.input_bounds()
    moves = rng.uniform(lo, hi, (2, plant.n_inputs))
    steps = np.concatenate([moves, np.repeat(moves[-1:], 3, axis=0)])
    states, jac = rollout.move_jacobian(x0, steps, 2)
    assert np.allclose(states, rollout.rollout(x0, steps), rtol=0, atol=1e-14)
    assert np.allclose(states[0], x0)
    h = 1e-6
    for j in range(2):
        for i in range(plant.n_inputs):
            bumped = moves.copy()
            bumped[j, i] += h
            up = rollout.rollout(x0, np.concatenate([bumped, np.repeat(bumped[-1:], 3, axis=0)]))
            assert np.allclose((up - states) / h, jac[..., j, i], rtol=1e-4, atol=1e-6)
    with pytest.raises(Exception, match="not of that form"):
        rollout.rollout(x0, rng.uniform(lo, hi, (5, plant.n_inputs)))


def test_condensed_and_single_shooting_close_the_same_loop(tmp_path, trained):
    """The two reduced-space embeddings of a horizon model (Ipopt on the condensed problem, SLSQP on
    single shooting) solve the same NLP: their closed loops agree and follow the setpoint change."""
    _, model = trained
    loops = {}
    solvers = {
        "condensed": {"name": "casadi-ipopt", "options": {"tol": 1e-10}},
        "shooting": {"name": "scipy-slsqp", "options": {"ftol": 1e-12, "maxiter": 500}},
    }
    for name, backend in solvers.items():
        loop = build(_experiment(model, steps=8, transcriber=name, backend=backend))
        loop.run(tmp_path / name)
        loops[name] = (loop, read_jsonl(tmp_path / name / "steps.jsonl"))
    condensed, shooting = loops["condensed"][1], loops["shooting"][1]
    assert all(r["status"] in ("optimal", "acceptable") for r in condensed + shooting)
    du, dy = closed_loop_differences(loops["condensed"][0].plant, condensed, shooting)
    assert du < SAME_NLP_TOL and dy < SAME_NLP_TOL, (du, dy)
    assert condensed[-1]["y"][0] < condensed[2]["y"][0]  # heading for the lower setpoint after step 3


def test_train_and_validate_from_the_command_line(tmp_path):
    """`train --surrogate horizon` takes the horizons from the plant's options and writes them into its
    command line as such; `validate-surrogate --json` reports the rollout error of every step."""
    cli = [sys.executable, "-m", "surrogate_nmpc.cli"]
    sets = ["--set", "plant.options.prediction_horizon=4", "--set", "plant.options.control_horizon=2"]
    out = tmp_path / "train"
    subprocess.run(
        [*cli, "-q", "train", "b1", "--surrogate", "horizon", *sets, "--width", "16", "--hidden-layers", "1"]
        + ["--samples", "200", "--epochs", "2", "--batch-size", "100", "--out", str(out)],
        check=True,
        capture_output=True,
    )
    metadata = json.loads((out / "b1-horizon.json").read_text())
    assert (
        metadata["architecture"]["prediction_horizon"] == 4
        and metadata["architecture"]["control_horizon"] == 2
    )
    command = metadata["training"]["command"]
    assert "--prediction-horizon" not in command and "plant.options.prediction_horizon=4" in command
    done = subprocess.run(
        [
            *cli,
            "validate-surrogate",
            "b1",
            "--surrogate",
            "horizon",
            *sets,
            "--model",
            str(out / "b1-horizon.json"),
        ]
        + ["--samples", "50", "--rollouts", "3", "--json"],
        check=True,
        capture_output=True,
        text=True,
    )
    report = json.loads(done.stdout)
    assert len(report["rollout_rms_per_step"]["C"]) == 4 and report["settings"]["horizon"] == 4


@pytest.mark.parametrize("plant", ["b1", "b2"])
def test_the_shipped_horizon_model_tracks_the_setpoint_change_as_the_mechanistic_loop(tmp_path, plant):
    """The shipped model on its plant's own horizons, condensed: the closed loop follows the setpoint
    change, close to the mechanistic loop's outputs and within 10 % of its summed stage cost."""
    from surrogate_nmpc.testing import closed_loop_cost

    options = {"b1": {"setpoint_changes": [[8, 0.3]]}, "b2": {"t_out_setpoint_changes": [[8, 312.0]]}}[plant]
    loops = {}
    for name, choices in (
        ("mechanistic", {}),
        ("horizon", {"surrogate": "horizon", "embedding": "efe"}),
    ):
        loop = build({"plant": {"name": plant, "options": options}, "steps": 25, **choices})
        loop.run(tmp_path / name)
        loops[name] = (loop, read_jsonl(tmp_path / name / "steps.jsonl"))
    (reference_loop, reference), (_, horizon) = loops["mechanistic"], loops["horizon"]
    assert all(r["status"] in ("optimal", "acceptable") for r in horizon)
    cost, reference_cost = (closed_loop_cost(reference_loop.plant, r) for r in (horizon, reference))
    assert abs(cost - reference_cost) <= 0.1 * reference_cost, (cost, reference_cost)
    _, dy = closed_loop_differences(reference_loop.plant, horizon, reference)
    assert dy < 0.05, dy


def test_a_model_of_another_surrogate_given_to_the_horizon_surrogate_is_refused_not_a_traceback():
    """A one-step model file named as the horizon surrogate's model: `misfit` leaves it to `bind`
    (it is the wrong file, not a configuration it was not trained for), which refuses it in one line."""
    from surrogate_nmpc.surrogates.neural import HorizonSurrogate, shipped_model

    plant = build({"plant": "b1", "steps": 1}).plant
    surrogate = HorizonSurrogate(HorizonSurrogate.Config(model=str(shipped_model(plant, "pinn"))))
    assert surrogate.misfit(plant) == ""
    with pytest.raises(ModelFileError, match="is a 'pinn' model, not 'horizon'"):
        surrogate.bind(plant)
