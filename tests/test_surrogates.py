"""Physics-informed surrogates: the loss, training, model files, shipped models' accuracy, ONNX export, CLI."""

import importlib.util
import json
import pickle
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import fake_distribution, needs, pythonpath_with

from surrogate_nmpc.errors import ConfigError, ModelFileError
from surrogate_nmpc.networks.activations import NAMES
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant, NonIsothermalPFRPlant
from surrogate_nmpc.plants.steam_reformer import SteamReformerPlant

pytestmark = needs("torch", "safetensors")

PLANTS = [IsothermalPFRPlant, NonIsothermalPFRPlant]
#: (plant, surrogate, bar on the normalized 40-step rollout RMS of every field)
SHIPPED = [("b1", "pinn", 0.01), ("b1", "picnn", 0.01), ("b2", "picnn", 0.02), ("b2", "pinn", 0.02)]


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def plant_named(name):
    return {"b1": IsothermalPFRPlant, "b2": NonIsothermalPFRPlant, "b3": SteamReformerPlant}[name]()


def samples(plant, n, seed=0):
    import torch

    from surrogate_nmpc.surrogates.physics_loss import uniform_samples

    return uniform_samples(plant, n, torch.Generator().manual_seed(seed))


def tiny_network(plant, kind, activation="tanh", seed=0):
    import torch

    from surrogate_nmpc.networks.description import Scaling
    from surrogate_nmpc.surrogates.architecture import CNNArchitecture, FNNArchitecture
    from surrogate_nmpc.surrogates.network import SurrogateNetwork

    architecture = (
        FNNArchitecture(hidden_layers=2, width=8, activation=activation)
        if kind == "pinn"
        else CNNArchitecture(conv_layers=2, channels=4, kernel_size=3, activation=activation)
    )
    torch.manual_seed(seed)
    return SurrogateNetwork(architecture, plant.state_shape, plant.n_inputs, Scaling.from_plant(plant))


def saved_tiny_model(tmp_path, plant, kind="pinn"):
    from surrogate_nmpc.surrogates.model_file import save_model

    network = tiny_network(plant, kind)
    _, meta = save_model(tmp_path / f"{plant.NAME}-{kind}", kind, network, plant, training={}, losses={})
    return network, meta


def bound(kind, plant, model=None):
    from surrogate_nmpc.surrogates.neural import PICNNSurrogate, PINNSurrogate

    cls = {"pinn": PINNSurrogate, "picnn": PICNNSurrogate}[kind]
    surrogate = cls(cls.Config(model=None if model is None else str(model)))
    surrogate.bind(plant)
    return surrogate


# ---- the physics-informed loss ------------------------------------------------------------------
@pytest.mark.parametrize("plant_cls", PLANTS)
def test_loss_vanishes_at_the_mechanistic_step_and_only_there(plant_cls):
    import torch

    from surrogate_nmpc.surrogates.physics_loss import PhysicsLoss

    plant = plant_cls()
    x, u = samples(plant, 16)
    exact = torch.tensor(np.stack([plant.predict_step(xi, ui) for xi, ui in zip(x.numpy(), u.numpy())]))
    loss = PhysicsLoss(plant)
    assert loss(lambda xb, ub: exact, x, u).item() < 1e-10**2
    assert loss.normalized_residual(exact, x, u).abs().max().item() < 1e-10
    lo, hi = plant.state_bounds()
    off_by_a_percent = exact + 0.01 * torch.tensor(hi - lo)
    assert loss(lambda xb, ub: off_by_a_percent, x, u).item() > 1e-5


def test_loss_projects_outputs_onto_the_state_domain_and_penalizes_the_distance(monkeypatch):
    """Outside the domain the residual is taken at the nearest point of it, plus the normalized distance."""
    import torch

    from surrogate_nmpc.surrogates.physics_loss import PhysicsLoss

    plant = IsothermalPFRPlant()
    x, u = samples(plant, 8)
    exact = torch.tensor(np.stack([plant.predict_step(xi, ui) for xi, ui in zip(x.numpy(), u.numpy())]))
    monkeypatch.setattr(IsothermalPFRPlant, "state_domain", lambda self: (exact.min().item(), np.inf))
    loss = PhysicsLoss(plant)
    below = exact.clone()
    below[:, 0, 0] = exact.min() - 0.09  # 10 % of the box below the domain, in one node of each sample
    predicted = below.clone().requires_grad_(True)
    value = loss(lambda xb, ub: predicted, x, u)
    expected_penalty = len(x) * 0.1**2 / exact.numel()
    residual_part = loss.normalized_residual(torch.clamp(below, min=exact.min()), x, u).square().mean()
    assert value.item() == pytest.approx(residual_part.item() + expected_penalty, rel=1e-9)
    value.backward()
    assert torch.all(predicted.grad[:, 0, 0] < 0)  # descending pushes the output back up into the domain


@pytest.mark.parametrize("plant_cls", PLANTS)
def test_batched_newton_step_is_the_mechanistic_step(plant_cls):
    from surrogate_nmpc.surrogates.validation import mechanistic_step

    plant = plant_cls()
    x, u = samples(plant, 8, seed=3)
    expected = np.stack([plant.predict_step(xi, ui) for xi, ui in zip(x.numpy(), u.numpy())])
    np.testing.assert_allclose(mechanistic_step(plant, x, u).numpy(), expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("plant_cls", [*PLANTS, SteamReformerPlant])
def test_coloured_newton_jacobian_is_the_dense_jacobian(plant_cls):
    import torch

    from surrogate_nmpc.surrogates.physics_loss import PhysicsLoss
    from surrogate_nmpc.surrogates.validation import ColouredJacobian

    plant = plant_cls()
    x, u = samples(plant, 3, seed=5)
    x_next = x.flip(0)
    n = plant.n_states
    normalized = PhysicsLoss(plant).normalized_residual
    residual = lambda xn, xk, uk: normalized(xn, xk, uk).reshape(n)
    jacobian = ColouredJacobian(residual, x[0], u[0])
    dense = torch.stack([torch.func.jacrev(residual)(a, b, c).reshape(n, n) for a, b, c in zip(x_next, x, u)])
    assert int(jacobian.colours.max()) + 1 <= n // 5  # a banded pattern: far fewer tangents than columns
    torch.testing.assert_close(jacobian(x_next, x, u), dense, rtol=1e-12, atol=1e-12)


def test_reachable_states_are_reactor_profiles_inside_the_bounds():
    import torch

    from surrogate_nmpc.surrogates.physics_loss import uniform_samples
    from surrogate_nmpc.surrogates.validation import reachable_states

    plant = NonIsothermalPFRPlant()
    lo, hi = (torch.tensor(b) for b in plant.state_bounds())
    x = reachable_states(plant, 300, torch.Generator().manual_seed(1), steps=40)
    assert x.shape == (300, *plant.state_shape) and bool(((x >= lo) & (x <= hi)).all())
    roughness = lambda s: (
        (s.diff(dim=-1) / (hi - lo)[:, 1:]).square().mean()
    ).item()  # neighbouring nodes' differences
    assert roughness(x) < 0.05 * roughness(uniform_samples(plant, 300, torch.Generator().manual_seed(1))[0])
    assert not torch.allclose(x[:40], x[40:80])  # the trajectories differ


def test_level_mix_samples_stay_in_the_box_and_reach_flat_profiles():
    import torch

    from surrogate_nmpc.surrogates.physics_loss import level_mix_samples, uniform_samples

    plant = NonIsothermalPFRPlant()
    lo, hi = (torch.tensor(b) for b in plant.state_bounds())
    u_lo, u_hi = (torch.tensor(b) for b in plant.input_bounds())

    def flat_share(x):  # profiles whose nodes all lie within 10 % of the field's range
        return ((x.amax(-1) - x.amin(-1)) / (hi - lo)[:, 0] < 0.1).double().mean().item()

    x, u = level_mix_samples(plant, 4000, torch.Generator().manual_seed(0))
    assert bool(((x >= lo) & (x <= hi)).all()) and bool(((u >= u_lo) & (u <= u_hi)).all())
    assert (
        flat_share(x) > 0.05
        and flat_share(uniform_samples(plant, 4000, torch.Generator().manual_seed(0))[0]) == 0
    )


# ---- training ----------------------------------------------------------------------------------
def tiny_training(plant, kind, **overrides):
    from surrogate_nmpc.surrogates.architecture import CNNArchitecture, FNNArchitecture
    from surrogate_nmpc.surrogates.training import TrainingConfig, train

    architecture = (
        FNNArchitecture(hidden_layers=2, width=8)
        if kind == "pinn"
        else CNNArchitecture(conv_layers=1, channels=4, kernel_size=3)
    )
    config = TrainingConfig(**{"samples": 1100, "epochs": 20, "batch_size": 50, "lr_step": 10, **overrides})
    return train(plant, architecture, config), config


@pytest.mark.parametrize("kind", ["pinn", "picnn"])
@pytest.mark.parametrize("plant_cls", PLANTS)
def test_a_few_hundred_iterations_reduce_the_loss(plant_cls, kind):
    run, _ = tiny_training(plant_cls(), kind)  # 20 epochs x 20 mini-batches
    assert run.stop_reason == "completed" and len(run.history) == 21
    assert run.best["test_loss"] < 0.5 * run.history[0]["test_loss"]
    assert run.best["train_loss"] < 0.5 * run.history[0]["train_loss"]


def test_float32_training_gives_a_float64_model():
    import torch

    run, _ = tiny_training(NonIsothermalPFRPlant(), "picnn", epochs=2, dtype="float32", sampling="level-mix")
    assert run.best["test_loss"] < run.history[0]["test_loss"]
    assert (
        all(p.dtype == torch.float64 for p in run.network.parameters())
        and run.network.x_lo.dtype == torch.float64
    )


def test_training_is_reproducible_with_a_seed():
    plant = IsothermalPFRPlant()
    first, second = (tiny_training(plant, "pinn", epochs=3)[0] for _ in range(2))
    other = tiny_training(plant, "pinn", epochs=3, seed=1)[0]
    a, b, c = (run.network.tensors() for run in (first, second, other))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not all(np.array_equal(a[k], c[k]) for k in a)


def forbid_unpickling(monkeypatch):
    import torch

    def forbidden(*args, **kwargs):
        raise AssertionError("something was unpickled")

    for module, name in (
        (pickle, "load"),
        (pickle, "loads"),
        (pickle, "Unpickler"),
        (torch, "load"),
        (np, "load"),
    ):
        monkeypatch.setattr(module, name, forbidden)


def test_training_resumed_from_a_checkpoint_ends_as_an_uninterrupted_run(tmp_path, monkeypatch):
    """3 epochs, then 3 more from the checkpoint (never unpickled), give the weights and history of 6 epochs in one go."""
    from surrogate_nmpc.surrogates.architecture import FNNArchitecture
    from surrogate_nmpc.surrogates.training import TrainingConfig, train

    plant = IsothermalPFRPlant()
    architecture = FNNArchitecture(hidden_layers=2, width=8)
    config = dict(samples=600, batch_size=50, lr_step=2)
    whole = train(plant, architecture, TrainingConfig(epochs=6, **config))
    checkpoint = tmp_path / "checkpoint.json"
    train(plant, architecture, TrainingConfig(epochs=3, **config), checkpoint=checkpoint, checkpoint_every=2)
    forbid_unpickling(monkeypatch)
    resumed = train(
        plant, architecture, TrainingConfig(epochs=6, **config), checkpoint=checkpoint, resume=True
    )
    a, b = whole.network.tensors(), resumed.network.tensors()
    assert all(np.allclose(a[k], b[k], rtol=0, atol=1e-12) for k in a)
    assert [row["epoch"] for row in resumed.history] == list(range(7))
    np.testing.assert_allclose(
        [r["test_loss"] for r in resumed.history], [r["test_loss"] for r in whole.history], rtol=1e-10
    )
    with pytest.raises(ConfigError, match=r"other settings \(lr\)"):
        train(
            plant,
            architecture,
            TrainingConfig(epochs=8, lr=0.5, **config),
            checkpoint=checkpoint,
            resume=True,
        )
    with pytest.raises(ConfigError, match="nothing to resume"):
        train(
            plant,
            architecture,
            TrainingConfig(epochs=8, **config),
            checkpoint=tmp_path / "none.json",
            resume=True,
        )


def test_a_save_stopped_between_its_two_files_leaves_the_previous_checkpoint_usable(tmp_path, monkeypatch):
    import torch

    from surrogate_nmpc.surrogates import checkpoint as ck

    path = tmp_path / "checkpoint.json"
    ck.save_checkpoint(path, {"w": torch.zeros(3)}, {"epoch": 1})

    def killed(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(ck, "write_json", killed)
    with pytest.raises(KeyboardInterrupt):  # the new tensors are written, the JSON is not
        ck.save_checkpoint(path, {"w": torch.ones(3)}, {"epoch": 2})
    info, tensors = ck.load_checkpoint(path)
    assert info["epoch"] == 1 and torch.equal(tensors["w"], torch.zeros(3))
    monkeypatch.undo()
    ck.save_checkpoint(path, {"w": torch.full((3,), 2.0)}, {"epoch": 3})
    info, tensors = ck.load_checkpoint(path)
    assert info["epoch"] == 3 and torch.equal(tensors["w"], torch.full((3,), 2.0))
    assert output_names(tmp_path) == {
        "checkpoint.json",
        "checkpoint-<sha>.safetensors",
    }  # the stale tensor files are gone


@pytest.mark.parametrize(
    "tamper, message",
    [
        (
            lambda t, m: t.write_bytes(t.read_bytes()[:-1] + bytes([t.read_bytes()[-1] ^ 1])),
            "SHA-256 differs",
        ),
        (lambda t, m: t.unlink(), "does not exist"),
        (
            lambda t, m: _edit_metadata(m, lambda d: d.update(format_version=0)),
            "not a version-1 surrogate-nmpc-checkpoint file",
        ),
        (
            lambda t, m: _edit_metadata(m, lambda d: d["tensors"].update(file="../elsewhere.safetensors")),
            "malformed entry Invalid name",
        ),
        (lambda t, m: _edit_metadata(m, lambda d: d.pop("schedule")), "does not fit this run ('schedule')"),
    ],
)
def test_a_damaged_checkpoint_is_refused_in_one_line(tmp_path, tamper, message):
    from surrogate_nmpc.surrogates.architecture import FNNArchitecture
    from surrogate_nmpc.surrogates.training import TrainingConfig, train

    plant, architecture, config = (
        IsothermalPFRPlant(),
        FNNArchitecture(hidden_layers=1, width=4),
        dict(samples=100, batch_size=50),
    )
    meta = tmp_path / "checkpoint.json"
    train(plant, architecture, TrainingConfig(epochs=1, **config), checkpoint=meta)
    tamper(next(tmp_path.glob("checkpoint-*.safetensors")), meta)
    with pytest.raises(ConfigError, match=re.escape(message)) as refused:
        train(plant, architecture, TrainingConfig(epochs=2, **config), checkpoint=meta, resume=True)
    assert "\n" not in str(refused.value)


def test_a_warm_restart_starts_from_the_model_weights_with_a_new_schedule(tmp_path):
    from surrogate_nmpc.surrogates.architecture import FNNArchitecture
    from surrogate_nmpc.surrogates.model_file import read_model
    from surrogate_nmpc.surrogates.training import TrainingConfig, save_training, train

    plant = IsothermalPFRPlant()
    architecture = FNNArchitecture(hidden_layers=2, width=8)
    config = dict(samples=600, batch_size=50)
    first = train(plant, architecture, TrainingConfig(epochs=4, **config))
    save_training(first, "pinn", plant, TrainingConfig(epochs=4, **config), tmp_path)
    initial = read_model(tmp_path / "b1-pinn.json")
    warm = train(plant, architecture, TrainingConfig(epochs=2, lr=1e-3, **config), initial=initial)
    # epoch 0 evaluates the loaded weights on the same samples: the first run's best test loss, not a random network's
    assert warm.history[0]["test_loss"] == pytest.approx(first.best["test_loss"], rel=1e-10)
    assert warm.history[1]["lr"] == 1e-3  # a schedule of its own
    assert warm.init_from == str(initial.path)
    checkpoint = tmp_path / "warm.json"
    train(
        plant,
        architecture,
        TrainingConfig(epochs=1, lr=1e-3, **config),
        initial=initial,
        checkpoint=checkpoint,
    )
    resumed = train(
        plant, architecture, TrainingConfig(epochs=2, lr=1e-3, **config), checkpoint=checkpoint, resume=True
    )
    assert resumed.init_from == str(initial.path)  # so the resumed run's model file still names it
    cold = train(plant, architecture, TrainingConfig(epochs=1, **config))
    assert cold.history[0]["test_loss"] > 2 * warm.history[0]["test_loss"]
    with pytest.raises(ConfigError, match="architecture"):
        train(
            plant,
            FNNArchitecture(hidden_layers=3, width=8),
            TrainingConfig(epochs=1, **config),
            initial=initial,
        )


def test_ctrl_c_keeps_the_best_model_so_far(tmp_path, monkeypatch):
    from surrogate_nmpc.surrogates import physics_loss
    from surrogate_nmpc.surrogates.model_file import read_model
    from surrogate_nmpc.surrogates.training import save_training

    calls = {"n": 0}
    original = physics_loss.PhysicsLoss.__call__
    per_epoch = 20 + 3  # 990 training samples in batches of 50, then 110 test samples in batches of 50

    def interrupt_in_epoch_three(self, *args):
        calls["n"] += 1
        if calls["n"] > 3 * per_epoch + 5:  # epochs 0 (evaluation only), 1 and 2 done, 3 under way
            raise KeyboardInterrupt
        return original(self, *args)

    monkeypatch.setattr(physics_loss.PhysicsLoss, "__call__", interrupt_in_epoch_three)
    plant = IsothermalPFRPlant()
    run, config = tiny_training(plant, "pinn")
    assert run.stop_reason == "interrupted" and len(run.history) == 3 and run.best_epoch in (1, 2)
    paths = save_training(run, "pinn", plant, config, tmp_path)
    model = read_model(paths["metadata"])
    assert model.metadata["training"]["stop_reason"] == "interrupted"
    assert paths["png"].stat().st_size > 0 and len(paths["csv"].read_text().splitlines()) == 4


# ---- model files -------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["pinn", "picnn"])
def test_save_load_round_trip_is_bit_identical(tmp_path, kind):
    """The loaded network computes what the saved one did, bit for bit, for the same call; a call of
    another batch shape may sum in another order (BLAS picks kernels by shape), so it agrees to rounding."""
    import torch

    plant = NonIsothermalPFRPlant()
    network, meta = saved_tiny_model(tmp_path, plant, kind)
    surrogate = bound(kind, plant, meta)
    x, u = samples(plant, 64, seed=5)
    with torch.no_grad():
        expected, expected_one = network(x, u).numpy(), network(x[3:4], u[3:4]).numpy()[0]
    assert np.array_equal(surrogate.predict(x.numpy(), u.numpy()), expected)
    unbatched = surrogate.predict(x.numpy()[3], u.numpy()[3])
    assert np.array_equal(unbatched, expected_one)
    np.testing.assert_allclose(unbatched, expected[3], rtol=1e-14, atol=0)
    assert surrogate.network.x_lo.dtype == torch.float64


#: (surrogate, architecture options, weight shapes on Benchmark 2: 2 fields x 10 nodes, 4 inputs)
PER_LAYER = [
    ("pinn", {"width": [24, 16]}, [(24, 24), (16, 24), (20, 16)]),
    ("picnn", {"channels": [6, 4], "kernel_size": 3}, [(6, 6, 3), (4, 6, 3), (20, 24)]),
]


@pytest.mark.parametrize("kind, options, weights", PER_LAYER, ids=["fnn-width", "cnn-channels"])
def test_per_layer_sizes_build_save_load_and_describe(tmp_path, kind, options, weights):
    import torch

    from surrogate_nmpc.networks.description import Scaling
    from surrogate_nmpc.surrogates.architecture import CNNArchitecture, FNNArchitecture
    from surrogate_nmpc.surrogates.model_file import read_model, save_model
    from surrogate_nmpc.surrogates.network import SurrogateNetwork

    plant = NonIsothermalPFRPlant()
    architecture = (FNNArchitecture if kind == "pinn" else CNNArchitecture)(**options)
    assert (architecture.hidden_layers if kind == "pinn" else architecture.conv_layers) == 2  # implied
    torch.manual_seed(0)
    network = SurrogateNetwork(architecture, plant.state_shape, plant.n_inputs, Scaling.from_plant(plant))
    assert [layer.weight.shape for layer in network.layers] == [torch.Size(w) for w in weights]
    _, meta = save_model(tmp_path / kind, kind, network, plant, training={}, losses={})
    stored = json.loads(meta.read_text())["architecture"]
    assert {k: stored[k] for k in options} == options  # the list, as given
    model = read_model(meta)
    assert model.architecture == architecture
    assert [model.tensors[f"layers.{i}.weight"].shape for i in range(3)] == weights
    loaded = bound(kind, plant, meta)
    description = loaded.description()
    assert [layer.weight.shape for layer in description.layers] == weights
    x, u = samples(plant, 32, seed=3)
    with torch.no_grad():
        expected = network(x, u).numpy()
    np.testing.assert_array_equal(loaded.predict(x.numpy(), u.numpy()), expected)
    np.testing.assert_allclose(description.evaluate(x.numpy(), u.numpy()), expected, rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"hidden_layers": 3, "width": [24, 16]}, "hidden_layers = 3 disagrees with width = [24, 16]"),
        ({"width": [24, 0]}, "give a positive integer or a list of them"),
        ({"width": []}, "an empty list gives no layers"),
        ({"width": True}, "give a positive integer or a list of them"),
        ({"kind": "cnn", "conv_layers": 1, "channels": [6, 4]}, "conv_layers = 1 disagrees with channels"),
    ],
)
def test_bad_per_layer_sizes_are_refused_in_one_line(options, message):
    from surrogate_nmpc.config import validate_options
    from surrogate_nmpc.surrogates.architecture import CNNArchitecture, FNNArchitecture

    cls = CNNArchitecture if options.get("kind") == "cnn" else FNNArchitecture
    with pytest.raises(ConfigError, match=re.escape(message)) as caught:
        validate_options(cls, options, "architecture")
    assert "\n" not in str(caught.value)


def test_equal_per_layer_sizes_are_the_one_size_and_one_size_reads_as_before():
    from surrogate_nmpc.surrogates.architecture import CNNArchitecture, FNNArchitecture

    assert FNNArchitecture(width=[24] * 6) == FNNArchitecture()
    assert FNNArchitecture(width=[24] * 6).model_dump() == FNNArchitecture().model_dump()
    assert CNNArchitecture(channels=[8, 8]).model_dump()["channels"] == 8
    assert FNNArchitecture(hidden_layers=2, width=[5, 3]).widths == [5, 3]
    assert FNNArchitecture(hidden_layers=3, width=5).widths == [5, 5, 5]


@pytest.mark.parametrize("name", ["b1-pinn", "b1-picnn", "b2-pinn", "b2-picnn", "b3-picnn"])
def test_shipped_models_with_one_width_load_and_keep_their_recorded_architecture(name):
    from importlib.resources import files

    from surrogate_nmpc.surrogates.model_file import read_model

    model = read_model(Path(str(files("surrogate_nmpc") / "models" / f"{name}.json")))
    recorded = model.metadata["architecture"]
    assert isinstance(recorded["width" if recorded["kind"] == "fnn" else "channels"], int)
    assert model.architecture.model_dump() == recorded


def test_loading_never_unpickles(tmp_path, monkeypatch):
    plant = IsothermalPFRPlant()
    _, meta = saved_tiny_model(tmp_path, plant)
    forbid_unpickling(monkeypatch)
    x, u = samples(plant, 4)
    assert bound("pinn", plant, meta).predict(x.numpy(), u.numpy()).shape == (4, 1, 10)


def _edit_metadata(meta, change):
    data = json.loads(meta.read_text())
    change(data)
    meta.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "tamper, message",
    [
        (lambda w, m: w.write_bytes(w.read_bytes()[:-8] + b"\x00" * 8), "SHA-256 differs"),
        (
            lambda w, m: _edit_metadata(m, lambda d: d["architecture"].update(width=9)),
            "tensor layers.0.weight",
        ),
        (
            lambda w, m: _edit_metadata(m, lambda d: d["architecture"].update(hidden_layers=3)),
            "missing ['layers.3.bias'",
        ),
        (
            lambda w, m: _edit_metadata(m, lambda d: d["architecture"].update(activation="softsign")),
            "invalid architecture",
        ),
        (lambda w, m: _edit_metadata(m, lambda d: d.pop("scaling")), "missing entries scaling"),
        (
            lambda w, m: _edit_metadata(m, lambda d: d["scaling"].update(u_hi=[0.0, 0.0])),
            "scaling is not a box",
        ),
        (lambda w, m: m.write_text("{not json"), "not valid JSON"),
        (lambda w, m: w.unlink(), "does not exist"),
    ],
)
def test_a_tampered_file_is_refused(tmp_path, tamper, message):
    plant = IsothermalPFRPlant()
    _, meta = saved_tiny_model(tmp_path, plant)
    tamper(meta.with_suffix(".safetensors"), meta)
    with pytest.raises(ModelFileError, match=message.replace("[", r"\[")):
        bound("pinn", plant, meta)


def test_unreadable_weights_with_a_matching_hash_are_refused(tmp_path):
    import hashlib

    plant = IsothermalPFRPlant()
    _, meta = saved_tiny_model(tmp_path, plant)
    weights = meta.with_suffix(".safetensors")
    weights.write_bytes(b"\xff" * 64)
    _edit_metadata(
        meta, lambda d: d["weights"].update(sha256=hashlib.sha256(weights.read_bytes()).hexdigest())
    )
    with pytest.raises(ModelFileError, match="not a readable safetensors file"):
        bound("pinn", plant, meta)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_weights_with_a_matching_hash_are_refused(tmp_path, value):
    import hashlib

    from safetensors.numpy import load_file, save_file

    plant = IsothermalPFRPlant()
    _, meta = saved_tiny_model(tmp_path, plant)
    weights = meta.with_suffix(".safetensors")
    tensors = load_file(str(weights))
    tensors["layers.1.bias"][3] = value
    save_file(tensors, str(weights))
    _edit_metadata(
        meta, lambda d: d["weights"].update(sha256=hashlib.sha256(weights.read_bytes()).hexdigest())
    )
    with pytest.raises(ModelFileError, match=r"tensor layers\.1\.bias has NaN or infinite values"):
        bound("pinn", plant, meta)


@pytest.mark.parametrize(
    "name, value", [("x_lo", -np.inf), ("x_hi", np.inf), ("u_lo", np.nan), ("u_hi", np.inf)]
)
def test_non_finite_scaling_is_refused(tmp_path, name, value):
    plant = IsothermalPFRPlant()
    _, meta = saved_tiny_model(tmp_path, plant)

    def set_first(data):  # JSON has no NaN or infinity, but Python's reader takes NaN and Infinity
        entry = data["scaling"][name]
        (entry[0] if isinstance(entry[0], list) else entry)[0] = value

    _edit_metadata(meta, set_first)
    with pytest.raises(ModelFileError, match=f"the scaling's {name} has NaN or infinite values"):
        bound("pinn", plant, meta)


@pytest.mark.parametrize(
    "plant, kind, message",
    [
        (IsothermalPFRPlant(IsothermalPFRPlant.Config(n_nodes=12)), "pinn", "n_nodes = 10.*n_nodes = 12"),
        (IsothermalPFRPlant(IsothermalPFRPlant.Config(dt=0.05)), "pinn", "dt = 0.1.*dt = 0.05"),
        (NonIsothermalPFRPlant(), "pinn", "name = 'b1'.*name = 'b2'"),
        (IsothermalPFRPlant(), "picnn", "is a 'pinn' model, not 'picnn'"),
    ],
)
def test_a_model_for_another_plant_or_surrogate_is_refused(tmp_path, plant, kind, message):
    _, meta = saved_tiny_model(tmp_path, IsothermalPFRPlant())
    with pytest.raises(ModelFileError, match=message):
        bound(kind, plant, meta)


def test_a_plant_without_a_shipped_model_says_how_to_get_one():
    from surrogate_nmpc.plants.pfr import IsothermalPFRPlant as B1

    class Other(B1):
        NAME = "no-model-plant"

    with pytest.raises(ModelFileError, match="surrogate-nmpc train no-model-plant --surrogate pinn"):
        bound("pinn", Other())


def test_a_model_trained_on_other_physics_is_refused_in_one_line_unless_allowed(tmp_path):
    from surrogate_nmpc.surrogates.neural import PINNSurrogate

    _, meta = saved_tiny_model(tmp_path, IsothermalPFRPlant())
    other = IsothermalPFRPlant(IsothermalPFRPlant.Config(k=2.0, length=2.0))
    with pytest.raises(ModelFileError) as refused:
        bound("pinn", other, meta)
    message = str(refused.value)
    assert "\n" not in message and "trained on other physics of plant 'b1'" in message
    assert "length = 1.0 (the plant has length = 2.0), k = 1.0 (the plant has k = 2.0)" in message
    assert "allow_config_mismatch = true" in message
    # the controller's options never block a model: horizons, weights, setpoints, bounds
    controller = IsothermalPFRPlant.Config(
        prediction_horizon=5, control_horizon=2, weight_c_out=3.0, c_out_setpoint=0.5, c_bounds=(0.05, 1.2)
    )
    assert "config_mismatch" not in bound("pinn", IsothermalPFRPlant(controller), meta).bound_model()
    allowed = PINNSurrogate(PINNSurrogate.Config(model=str(meta), allow_config_mismatch=True))
    allowed.bind(other)
    assert allowed.bound_model()["config_mismatch"] == {"length": [1.0, 2.0], "k": [1.0, 2.0]}


def test_a_model_file_without_the_plant_config_record_still_loads_checked_on_dt(tmp_path):
    _, meta = saved_tiny_model(tmp_path, IsothermalPFRPlant())
    _edit_metadata(meta, lambda d: d["plant"].pop("config"))  # as files of earlier versions
    bound("pinn", IsothermalPFRPlant(IsothermalPFRPlant.Config(k=2.0)), meta)
    with pytest.raises(ModelFileError, match=r"dt = 0\.1 \(the plant has dt = 0\.05\)"):
        bound("pinn", IsothermalPFRPlant(IsothermalPFRPlant.Config(dt=0.05)), meta)
    # a record that lacks an option added since compares that option at its default
    _edit_metadata(meta, lambda d: d["plant"].update(config={"dt": 0.1, "n_nodes": 10, "length": 1.0}))
    bound("pinn", IsothermalPFRPlant(), meta)
    with pytest.raises(ModelFileError, match=r"k = 1\.0 \(the plant has k = 3\.0\)"):
        bound("pinn", IsothermalPFRPlant(IsothermalPFRPlant.Config(k=3.0)), meta)


@pytest.mark.parametrize("name", ["b1-pinn", "b1-picnn", "b2-pinn", "b2-picnn", "b3-picnn"])
def test_shipped_models_record_the_plant_config_they_were_trained_on(name):
    from importlib.resources import files

    from surrogate_nmpc.surrogates.model_file import physics_differences, read_model

    model = read_model(Path(str(files("surrogate_nmpc") / "models" / f"{name}.json")))
    plant = plant_named(name.split("-")[0])
    assert set(model.metadata["plant"]["config"]) == set(type(plant.config).model_fields)
    assert physics_differences(model.metadata["plant"]["config"], plant) == {}


def test_every_plant_option_is_physics_or_a_declared_controller_option():
    from surrogate_nmpc.interfaces.plant import PlantConfig

    assert IsothermalPFRPlant.Config().physics_options() == {
        "dt": 0.1,
        "n_nodes": 10,
        "length": 1.0,
        "k": 1.0,
    }
    assert "kinetics" in SteamReformerPlant.Config().physics_options()
    assert "weight_t_out" not in NonIsothermalPFRPlant.Config().physics_options()
    with pytest.raises(TypeError, match="CONTROLLER_FIELDS names no option weight_typo"):

        class Typo(PlantConfig):
            CONTROLLER_FIELDS = PlantConfig.CONTROLLER_FIELDS | {"weight_typo"}


def test_a_surrogate_used_before_binding_says_so():
    from surrogate_nmpc.errors import NotBoundError
    from surrogate_nmpc.surrogates.neural import PINNSurrogate

    with pytest.raises(NotBoundError, match=r"'pinn' is used before `bind\(plant\)`"):
        PINNSurrogate().predict(np.zeros((1, 10)), np.zeros(2))


def test_binding_leaves_the_thread_count_to_the_assembly():
    """torch's thread count is the whole process's: binding a surrogate does not change it, assembling a
    closed loop sets the surrogate's `torch_threads` option."""
    import torch

    from surrogate_nmpc.assembly import assemble
    from surrogate_nmpc.config import experiment_config
    from surrogate_nmpc.plugins import load_registry

    torch.set_num_threads(2)
    bound("pinn", IsothermalPFRPlant())
    assert torch.get_num_threads() == 2
    assemble(experiment_config({"plant": "b1", "surrogate": "pinn", "embedding": "efe"}), load_registry())
    assert torch.get_num_threads() == 1


# ---- the layer description and ONNX ----------------------------------------------------------------
@pytest.mark.parametrize("activation", NAMES)
@pytest.mark.parametrize("kind", ["pinn", "picnn"])
def test_description_and_its_dense_equivalent_compute_the_network(kind, activation):
    import torch

    plant = NonIsothermalPFRPlant()
    network = tiny_network(plant, kind, activation)
    description = network.describe()
    x, u = samples(plant, 32)
    with torch.no_grad():
        expected = network(x, u).numpy()
    for d in (description, description.dense_equivalent()):
        np.testing.assert_allclose(d.evaluate(x.numpy(), u.numpy()), expected, rtol=1e-13, atol=1e-12)
    assert {layer.kind for layer in description.dense_equivalent().layers} == {"dense"}
    assert description.layers[-1].activation is None and description.layers[0].activation.name == activation


@needs("onnx", "onnxruntime")
@pytest.mark.parametrize("plant_name, kind", [(p, k) for p, k, _ in SHIPPED])
def test_onnx_export_matches_torch(tmp_path, plant_name, kind):
    from surrogate_nmpc.networks.onnx_writer import export_onnx, max_difference

    plant = plant_named(plant_name)
    surrogate = bound(kind, plant)
    path = export_onnx(surrogate.description(), tmp_path / "model.onnx")
    assert max_difference(path, surrogate.predict, plant) < 1e-9


def omlt_outputs(path, x, u):
    """The outputs of OMLT's full-space formulation of the exported file, read as a user would (the
    file, its `.bounds.json`, OffsetScaling from its `.scaling.json`), with its inputs fixed at each
    row of (x, u): every other variable computed from the one constraint that leaves it alone free."""
    import onnx
    import pyomo.environ as pyo
    from omlt import OffsetScaling, OmltBlock
    from omlt.io import load_onnx_neural_network, load_onnx_neural_network_with_bounds
    from omlt.io.input_bounds import load_input_bounds
    from omlt.neuralnet import FullSpaceNNFormulation
    from pyomo.core.expr.visitor import identify_variables
    from pyomo.util.calc_var_value import calculate_variable_from_constraint

    bounds = load_onnx_neural_network_with_bounds(str(path)).scaled_input_bounds
    assert set(bounds.values()) == {(-1.0, 1.0)} and len(bounds) == x[0].size + u.shape[1]
    scaling = OffsetScaling(**json.loads(Path(f"{path}.scaling.json").read_text()))
    net = load_onnx_neural_network(onnx.load(str(path)), scaling, load_input_bounds(f"{path}.bounds.json"))
    outputs = []
    for r in np.concatenate([x.reshape(len(x), -1), u], axis=1):
        m = pyo.ConcreteModel()
        m.nn = OmltBlock()
        m.nn.build_formulation(FullSpaceNNFormulation(net))
        for i, value in enumerate(r):
            m.nn.inputs[i].fix(value)
        pending = [(c, list(identify_variables(c.body))) for c in m.nn.component_data_objects(pyo.Constraint)]
        while pending:
            left = []
            for c, variables in pending:
                free = [v for v in variables if not v.fixed]
                if len(free) == 1:
                    calculate_variable_from_constraint(free[0], c)
                    free[0].fix()
                elif free:
                    left.append((c, variables))
            assert len(left) < len(pending), "the formulation is not a chain of assignments"
            pending = left
        outputs.append([pyo.value(v) for v in m.nn.outputs.values()])
    return np.array(outputs)


def random_states_and_inputs(plant, n=3, seed=0):
    rng = np.random.default_rng(seed)
    (x_lo, x_hi), (u_lo, u_hi) = plant.state_bounds(), plant.input_bounds()
    return rng.uniform(x_lo, x_hi, (n, *plant.state_shape)), rng.uniform(u_lo, u_hi, (n, plant.n_inputs))


def torch_outputs(network, x, u):
    import torch

    with torch.no_grad():
        return network(torch.from_numpy(x), torch.from_numpy(u)).numpy().reshape(len(x), -1)


@needs("onnx", "omlt")
@pytest.mark.parametrize("kind", ["pinn", "picnn"])
def test_omlt_reads_the_export_and_its_formulation_computes_the_network(tmp_path, kind):
    import onnx

    from surrogate_nmpc.networks.onnx_writer import export_onnx

    plant = IsothermalPFRPlant()
    surrogate = bound(kind, plant)
    path = export_onnx(surrogate.description(), tmp_path / "model.onnx")
    graph = onnx.load(str(path)).graph
    assert [i.name for i in graph.input] == ["x"] and {n.op_type for n in graph.node} == {"Gemm", "Tanh"}
    x, u = random_states_and_inputs(plant)
    np.testing.assert_allclose(
        omlt_outputs(path, x, u), torch_outputs(surrogate.network, x, u), rtol=0, atol=1e-8
    )


@needs("onnx", "onnxruntime", "omlt")
def test_a_relu_network_exports_as_relu_nodes_omlt_reads(tmp_path):
    import onnx
    from omlt.io import load_onnx_neural_network_with_bounds

    from surrogate_nmpc.networks.onnx_writer import export_onnx, max_difference

    plant = IsothermalPFRPlant()
    network = tiny_network(plant, "pinn", "relu")
    path = export_onnx(network.describe(), tmp_path / "relu.onnx")
    assert {n.op_type for n in onnx.load(str(path)).graph.node} == {"Gemm", "Relu"}
    layers = list(load_onnx_neural_network_with_bounds(str(path)).layers)[1:]
    assert [layer.activation for layer in layers] == ["relu", "relu", "linear"]
    assert max_difference(path, network.describe().evaluate, plant) < 1e-9


@needs("onnx")
@pytest.mark.parametrize("activation", ["leaky_relu", "elu", "silu"])
def test_export_refuses_what_omlt_cannot_read(tmp_path, activation):
    from surrogate_nmpc.errors import UnsupportedModelError
    from surrogate_nmpc.networks.onnx_writer import export_onnx

    network = tiny_network(IsothermalPFRPlant(), "pinn", activation)
    with pytest.raises(
        UnsupportedModelError, match=f"uses {activation}.*takes only tanh, sigmoid, softplus, relu"
    ):
        export_onnx(network.describe(), tmp_path / "out.onnx")
    assert not (tmp_path / "out.onnx").exists()


@needs("onnx", "onnxruntime", "omlt")
def test_softplus_exports_as_softplus_nodes_for_omlt_and_onnx_runtime_checks_them_expanded(tmp_path):
    import onnx

    from surrogate_nmpc.networks.onnx_writer import export_onnx, max_difference

    plant = IsothermalPFRPlant()
    network = tiny_network(plant, "picnn", "softplus")
    path = export_onnx(network.describe(), tmp_path / "m.onnx")
    assert {n.op_type for n in onnx.load(str(path)).graph.node} == {"Gemm", "Softplus"}
    assert max_difference(path, network.describe().evaluate, plant) < 1e-9
    x, u = random_states_and_inputs(plant)
    np.testing.assert_allclose(omlt_outputs(path, x, u), torch_outputs(network, x, u), rtol=0, atol=1e-8)


def onnx_surrogate(path, plant, **options):
    from surrogate_nmpc.surrogates.imported import OnnxSurrogate

    surrogate = OnnxSurrogate(OnnxSurrogate.Config(model=str(path), **options))
    surrogate.bind(plant)
    return surrogate


@needs("onnx")
@pytest.mark.parametrize("plant_name, kind", [(p, k) for p, k, _ in SHIPPED])
def test_an_export_fed_back_as_an_onnx_surrogate_predicts_what_the_network_does(tmp_path, plant_name, kind):
    """The file is in scaled units; its metadata names the scaling, so it is read in plant units."""
    from surrogate_nmpc.networks.onnx_writer import export_onnx

    plant = plant_named(plant_name)
    surrogate = bound(kind, plant)
    path = export_onnx(surrogate.description(), tmp_path / "model.onnx")
    fed_back = onnx_surrogate(path, plant)
    x, u = random_states_and_inputs(plant, n=20)
    (x_lo, x_hi) = plant.state_bounds()
    gap = np.abs(fed_back.predict(x, u) - surrogate.predict(x, u)) / (x_hi - x_lo)
    assert gap.max() < 1e-9


@needs("onnx")
def test_an_export_fed_back_gives_the_closed_loop_of_the_network_it_was_exported_from(tmp_path):
    from conftest import read_jsonl

    from surrogate_nmpc import build
    from surrogate_nmpc.networks.onnx_writer import export_onnx
    from surrogate_nmpc.testing import SHORT_HORIZON

    plant = IsothermalPFRPlant()
    path = export_onnx(bound("pinn", plant).description(), tmp_path / "b1-pinn.onnx")
    records = {}
    for label, surrogate in (("pinn", "pinn"), ("onnx", {"name": "onnx", "options": {"model": str(path)}})):
        config = {
            "plant": {"name": "b1", "options": SHORT_HORIZON},
            "embedding": "efe",
            "surrogate": surrogate,
        }
        summary = build({**config, "steps": 3}).run(tmp_path / label)
        assert summary["completed"] and summary["n_failed"] == 0, (label, summary["failure"])
        records[label] = read_jsonl(tmp_path / label / "steps.jsonl")
    (x_lo, x_hi), (u_lo, u_hi) = plant.state_bounds(), plant.input_bounds()
    for key, span in (("x", x_hi - x_lo), ("u", u_hi - u_lo)):
        pinn, fed_back = (np.array([step[key] for step in records[label]]) for label in ("pinn", "onnx"))
        np.testing.assert_allclose(fed_back / span, pinn / span, rtol=0, atol=1e-6, err_msg=key)


@needs("onnx")
def test_an_export_whose_sidecars_are_missing_or_altered_is_refused(tmp_path):
    import onnx

    from surrogate_nmpc.networks.onnx_writer import EXPORT_KEY, export_onnx

    plant = IsothermalPFRPlant()
    path = export_onnx(bound("pinn", plant).description(), tmp_path / "model.onnx")
    scaling, bounds = Path(f"{path}.scaling.json"), Path(f"{path}.bounds.json")
    with pytest.raises(ConfigError, match="is a surrogate-nmpc export.*residual.*do not apply"):
        onnx_surrogate(path, plant, residual=True)
    written = {file: file.read_text() for file in (scaling, bounds)}
    altered = json.loads(written[scaling])
    altered["factor_inputs"][0] *= 1.5
    for file, text, message in (
        (scaling, None, r"sidecar .*model\.onnx\.scaling\.json is missing; export writes the three files"),
        (bounds, None, r"sidecar .*model\.onnx\.bounds\.json is missing"),
        (scaling, json.dumps(altered), r"scaling\.json does not match what export wrote beside"),
        (bounds, "[]", r"bounds\.json does not match"),
        (scaling, "{not json", r"scaling\.json' is not valid JSON"),
    ):
        if text is None:
            file.unlink()
        else:
            file.write_text(text)
        with pytest.raises(ModelFileError, match=f"^surrogate 'onnx': .*{message}") as refused:
            onnx_surrogate(path, plant)
        assert "\n" not in str(refused.value)
        file.write_text(written[file])
    model = onnx.load(str(path))
    onnx.helper.set_model_props(model, {EXPORT_KEY: json.dumps({"format": 99, "scaling": {}})})
    onnx.save(model, str(path))
    with pytest.raises(ModelFileError, match="export of format 99; this version reads format 1"):
        onnx_surrogate(path, plant)


# ---- shipped models ----------------------------------------------------------------------------
@pytest.mark.parametrize("plant_name, kind, bar", SHIPPED)
def test_shipped_models_meet_the_accuracy_bars(plant_name, kind, bar):
    from surrogate_nmpc.surrogates.validation import ValidationConfig, validate

    plant = plant_named(plant_name)
    surrogate = bound(kind, plant)
    report = validate(plant, surrogate.network, ValidationConfig(samples=500, rollouts=20, seed=7))
    assert set(report["rollout_rms"]) == set(plant.FIELDS)
    assert all(value <= bar for value in report["rollout_rms"].values()), report["rollout_rms"]


def test_shipped_benchmark_3_model_is_as_accurate_as_its_documented_validation():
    """A short validation (200 one-step samples, 8 rollouts; the documented one takes 4.5 minutes):
    one-step RMS 0.013-0.024 there, so 0.03 catches a wrong or damaged model; the rollouts must meet
    the issue's bar of 0.05 (0.014-0.035 over the documented 100)."""
    from surrogate_nmpc.surrogates.validation import ValidationConfig, validate

    plant = plant_named("b3")
    report = validate(
        plant, bound("picnn", plant).network, ValidationConfig(samples=200, rollouts=8, seed=12345)
    )
    assert all(value <= 0.03 for value in report["one_step_rms"].values()), report["one_step_rms"]
    assert all(value <= 0.05 for value in report["rollout_rms"].values()), report["rollout_rms"]


# ---- command line ------------------------------------------------------------------------------
def run_cli(capsys, *argv):
    from surrogate_nmpc.cli import main

    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def trained_metadata(capsys, *argv) -> dict:
    """`train` run with `argv` (which names its --out), checked to succeed: its b1-pinn.json, read."""
    status, _, err = run_cli(capsys, *argv)
    assert status == 0, err
    return json.loads((Path(argv[argv.index("--out") + 1]) / "b1-pinn.json").read_text())


def output_names(folder):
    """The names of the files in `folder`, a checkpoint's tensor file (named by its hash) as `checkpoint-<sha>.safetensors`."""
    names = [
        re.sub(r"^checkpoint-[0-9a-f]{16}\.safetensors$", "checkpoint-<sha>.safetensors", p.name)
        for p in folder.iterdir()
    ]
    assert len(names) == len(set(names))
    return set(names)


def test_cli_train_then_validate_and_export(tmp_path, capsys):
    out = tmp_path / "run"
    flags = [
        "train",
        "b1",
        "--surrogate",
        "picnn",
        "--samples",
        "400",
        "--batch-size",
        "100",
        "--conv-layers",
        "1",
        "--channels",
        "4",
        "--threads",
        "1",
        "--out",
        str(out),
    ]
    status, _, err = run_cli(capsys, *flags, "--epochs", "2")
    assert status == 0, err
    assert "train b1 cnn" in err and "completed after 2 epochs" in err  # progress bar and summary
    assert output_names(out) == {
        "b1-picnn.json",
        "b1-picnn.safetensors",
        "b1-picnn-losses.csv",
        "b1-picnn-losses.png",
        "checkpoint.json",
        "checkpoint-<sha>.safetensors",
        ".lock",
    }
    status, _, err = run_cli(
        capsys, *flags, "--resume", "--epochs", "3"
    )  # one more epoch from the checkpoint
    assert status == 0 and "completed after 3 epochs" in err, err
    assert "checkpoint-<sha>.safetensors" in output_names(out)  # the new tensors, and only them
    status, _, err = run_cli(capsys, *flags, "--resume", "--epochs", "4", "--lr", "0.5")
    assert status == 2 and "other settings (lr)" in err
    status, _, err = run_cli(capsys, *flags, "--epochs", "3")  # neither --resume nor --overwrite: kept
    assert (
        status == 2
        and "already holds a training run" in err
        and "checkpoint-<sha>.safetensors" in output_names(out)
    )
    meta = json.loads((out / "b1-picnn.json").read_text())
    assert meta["training"]["command"].startswith(
        "surrogate-nmpc train b1 --surrogate picnn --conv-layers 1 --channels 4"
    )
    assert meta["plant"]["dt"] == 0.1 and meta["library_version"]

    model = str(out / "b1-picnn.json")
    status, stdout, err = run_cli(
        capsys,
        "validate-surrogate",
        "b1",
        "--surrogate",
        "picnn",
        "--model",
        model,
        "--samples",
        "50",
        "--rollouts",
        "4",
        "--json",
    )
    assert status == 0, err
    report = json.loads(stdout)
    assert {"one_step_rms", "rollout_rms", "rollout_max"} <= set(report) and set(report["rollout_rms"]) == {
        "C"
    }
    if importlib.util.find_spec("onnxruntime") and importlib.util.find_spec("onnx"):
        status, stdout, err = run_cli(
            capsys,
            "export",
            "b1",
            "--surrogate",
            "picnn",
            "--model",
            model,
            "--onnx",
            str(tmp_path / "m.onnx"),
        )
        assert status == 0 and "ONNX Runtime matches the surrogate" in stdout, err


class _Payload:
    """Unpickled, it creates `marker`: what a crafted checkpoint could do with any code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').close()",)


@pytest.mark.parametrize(
    "where, message",
    [
        ("checkpoint.json", "checkpoint.json' is not UTF-8 text"),
        ("checkpoint.safetensors", "checkpoint.safetensors is not a readable safetensors file"),
    ],
)
def test_a_pickle_in_place_of_a_checkpoint_is_refused_without_running(tmp_path, capsys, where, message):
    import hashlib
    import io

    import torch

    marker = tmp_path / "payload-ran"
    buffer = io.BytesIO()
    torch.save(_Payload(marker), buffer)  # a crafted pickle, as torch.save writes checkpoints
    payload = buffer.getvalue()
    torch.load(io.BytesIO(payload), weights_only=False)
    assert marker.exists()  # the payload does run when unpickled, as `train --resume` used to
    marker.unlink()
    out = tmp_path / "run"
    out.mkdir()
    (out / where).write_bytes(payload)
    if where == "checkpoint.safetensors":  # named by a well-formed JSON file, with its hash
        (out / "checkpoint.json").write_text(
            json.dumps(
                {
                    "format": "surrogate-nmpc-checkpoint",
                    "format_version": 1,
                    "tensors": {"file": where, "sha256": hashlib.sha256(payload).hexdigest()},
                }
            )
        )
    status, _, err = run_cli(
        capsys, "train", "b1", "--surrogate", "pinn", "--out", str(out), "--resume", "--quiet"
    )
    assert status == 2 and err.count("\n") == 1 and message in err, err
    assert not marker.exists()


def test_cli_errors_are_one_line(tmp_path, capsys):
    status, _, err = run_cli(
        capsys, "validate-surrogate", "b1", "--surrogate", "pinn", "--model", str(tmp_path / "none.json")
    )
    assert status == 2 and err.count("\n") == 1 and "does not exist" in err
    status, _, err = run_cli(capsys, "train", "b1", "--surrogate", "pinn", "--channels", "8")
    assert status == 2 and err.count("\n") == 1 and "unknown option" in err


def test_cli_trains_per_layer_widths(tmp_path, capsys):
    out = tmp_path / "run"
    meta = trained_metadata(
        capsys,
        *("train", "b1", "--surrogate", "pinn", "--width", "6,4", "--samples", "200", "--batch-size", "100"),
        *("--epochs", "2", "--threads", "1", "--quiet", "--out", str(out)),
    )
    assert meta["architecture"]["hidden_layers"] == 2 and meta["architecture"]["width"] == [6, 4]
    assert " --hidden-layers 2 --width 6,4 " in meta["training"]["command"]  # as the flag takes it back
    network = bound("pinn", IsothermalPFRPlant(), out / "b1-pinn.json").network
    assert [tuple(layer.weight.shape) for layer in network.layers] == [(6, 12), (4, 6), (10, 4)]


@pytest.mark.parametrize(
    "surrogate, flags, message",
    [
        ("pinn", ["--width", "24,x"], "--width '24,x': give a positive integer, or comma-separated"),
        ("pinn", ["--width", "0"], "--width '0': give a positive integer"),
        ("pinn", ["--width", "-3"], "--width '-3': give a positive integer"),
        ("picnn", ["--channels", "16,,8"], "--channels '16,,8': give a positive integer"),
        (
            "pinn",
            ["--hidden-layers", "3", "--width", "24,16"],
            "hidden_layers = 3 disagrees with width = [24, 16], which gives 2 layers",
        ),
        (
            "picnn",
            ["--conv-layers", "3", "--channels", "16,8"],
            "conv_layers = 3 disagrees with channels = [16, 8]",
        ),
    ],
)
def test_bad_per_layer_flags_are_one_line_errors(tmp_path, capsys, monkeypatch, surrogate, flags, message):
    from surrogate_nmpc.surrogates import training

    def no_work(*args, **kwargs):
        raise AssertionError("training started with a bad architecture")

    monkeypatch.setattr(training, "train", no_work)
    status, _, err = run_cli(capsys, "train", "b1", "--surrogate", surrogate, *flags, "--out", str(tmp_path))
    assert status == 2 and err.count("\n") == 1 and message in err, err


@pytest.mark.parametrize("threads", ["0", "-2"])
def test_train_with_fewer_than_one_thread_is_one_line_before_any_work(tmp_path, capsys, monkeypatch, threads):
    from surrogate_nmpc.surrogates import training

    def no_work(*args, **kwargs):
        raise AssertionError("training started with no thread")

    monkeypatch.setattr(training, "train", no_work)
    status, _, err = run_cli(
        capsys, "train", "b1", "--surrogate", "pinn", "--threads", threads, "--out", str(tmp_path)
    )
    assert (
        status == 2
        and err
        == f"surrogate-nmpc: error: --threads {threads}: torch needs at least 1 thread (leave it out for torch's choice)\n"
    )


@pytest.mark.parametrize(
    "command, flag, where, message",
    [
        ("train", "--out", lambda f: f, "{f}: {f} is a file, not a folder"),
        ("train", "--out", lambda f: f / "run", "{f}/run: {f} is a file, not a folder"),
        ("train", "--out", lambda f: "/proc/run", "/proc/run: /proc is not writable"),
        ("export", "--onnx", lambda f: f.parent, "{d}: {d} is a folder, not a file"),
        ("export", "--onnx", lambda f: f / "m.onnx", "{f}/m.onnx: {f} is a file, not a folder"),
        ("export", "--onnx", lambda f: "/proc/m.onnx", "/proc/m.onnx: /proc is not writable"),
    ],
    ids=[
        "train-file",
        "train-under-file",
        "train-read-only",
        "export-folder",
        "export-under-file",
        "export-read-only",
    ],
)
def test_cli_refuses_an_output_it_cannot_write_before_any_work(
    tmp_path, capsys, monkeypatch, command, flag, where, message
):
    from surrogate_nmpc.cli import export
    from surrogate_nmpc.surrogates import training

    if command == "export" and not importlib.util.find_spec("onnx"):
        pytest.skip("needs onnx")
    if "/proc" in message and not sys.platform.startswith("linux"):
        pytest.skip("needs Linux's /proc")

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the output path was checked")

    monkeypatch.setattr(training, "train", no_work)
    monkeypatch.setattr(export, "bound_surrogate", no_work)
    file = tmp_path / "a.txt"
    file.write_text("not a folder")
    status, _, err = run_cli(capsys, command, "b1", "--surrogate", "pinn", flag, str(where(file)))
    assert status == 2 and err == f"surrogate-nmpc: error: {flag} {message.format(f=file, d=tmp_path)}\n"


def tiny_train(out, *flags) -> list[str]:
    """`train b1 --surrogate pinn` with a one-layer network of 4 neurons into `out`, and `flags`."""
    tiny = ["--hidden-layers", "1", "--width", "4", "--threads", "1", "--batch-size", "100"]
    return ["train", "b1", "--surrogate", "pinn", *tiny, "--out", str(out), *flags]


def test_train_time_limit_stops_after_an_epoch_and_writes_the_best_model(tmp_path, capsys):
    out = tmp_path / "run"
    flags = tiny_train(out, "--samples", "300")
    status, _, err = run_cli(capsys, *flags, "--quick", "--time-limit", "0.001")
    assert status == 0, err
    assert "--quick: --epochs 100 --lr-step 10\n" in err  # what the preset set (--samples was given)
    assert "time limit after 1 epochs" in err
    meta = json.loads((out / "b1-pinn.json").read_text())
    training = meta["training"]
    assert training["stop_reason"] == "time limit" and training["time_limit_s"] == 0.001
    assert (training["epochs_run"], training["epochs"], training["lr_step"]) == (1, 100, 10)
    assert "--epochs 100" in training["command"] and "--time-limit 0.001" in training["command"]
    assert (out / "checkpoint.json").is_file()
    bound("pinn", IsothermalPFRPlant(), out / "b1-pinn.json")
    # resumed with another budget: the time limit, like --epochs, may change
    status, _, err = run_cli(capsys, *flags, "--quick", "--resume", "--epochs", "3", "--time-limit", "600")
    assert status == 0 and "completed after 3 epochs" in err, err


def test_train_and_validate_take_plant_options_and_the_model_records_them(tmp_path, capsys):
    out = tmp_path / "run"
    meta = trained_metadata(
        capsys,
        *tiny_train(out, "--samples", "200", "--epochs", "2", "--quiet"),
        *("--set", "plant.options.k=2.5", "--set", "plant.options.prediction_horizon=17"),
        *("--state-range", "C=0.2,0.6", "--input-range", "F=0.25,0.75"),
    )
    assert meta["plant"]["config"]["k"] == 2.5 and meta["plant"]["config"]["prediction_horizon"] == 17
    assert meta["training"]["state_ranges"] == {"C": [0.2, 0.6]}
    assert meta["training"]["input_ranges"] == {"F": [0.25, 0.75]}
    assert "--set plant.options.k=2.5 " in meta["training"]["command"]
    assert "--state-range C=0.2,0.6 --input-range F=0.25,0.75 " in meta["training"]["command"]
    model = str(out / "b1-pinn.json")
    validate = ("validate-surrogate", "b1", "--surrogate", "pinn", "--model", model, "--samples", "20")
    validate += ("--rollouts", "1", "--json")
    status, _, err = run_cli(capsys, *validate)  # the default plant has k = 1
    assert status == 2 and err.count("\n") == 1 and "k = 2.5 (the plant has k = 1.0)" in err, err
    status, stdout, err = run_cli(capsys, *validate, "--set", "plant.options.k=2.5")
    assert status == 0 and json.loads(stdout)["model"] == model, err
    status, stdout, err = run_cli(capsys, *validate, "--allow-config-mismatch", "--state-range", "C=0.2,0.6")
    assert status == 0, err
    assert json.loads(stdout)["settings"]["state_ranges"] == {"C": [0.2, 0.6]}  # the one-step samples'
    status, _, err = run_cli(capsys, *validate, "--set", "plant.options.k=2.5", "--input-range", "Q=0,1")
    assert status == 2 and "plant 'b1' has no input of that name" in err, err


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--set", "plant.options.nope=1"], "plant.options.nope: unknown option (value 1)"),
        (["--set", "plant.options.k=fast"], "plant.options.k: Input should be a valid number"),
        (["--set", "steps=3"], "--set steps: this command takes plant options only"),
        (["--set", "plant.options.k"], "--set 'plant.options.k': write KEY=VALUE"),
        (["--state-range", "C=0.2"], "--state-range 'C=0.2': write NAME=LO,HI"),
        (["--input-range", "Q=0,1"], "sampling range for 'Q': plant 'b1' has no input of that name"),
        (["--state-range", "C=0.5,0.2"], "C: the range needs finite low < high"),
    ],
)
def test_bad_plant_options_and_ranges_are_one_line_errors(tmp_path, capsys, flags, message):
    status, _, err = run_cli(capsys, *tiny_train(tmp_path / "run", "--samples", "20", "--quiet", *flags))
    assert status == 2 and err.count("\n") == 1 and message in err, err


def test_sampling_ranges_from_a_toml_table_replace_a_field_s_bounds(tmp_path):
    import torch

    from surrogate_nmpc.surrogates.physics_loss import level_mix_samples, uniform_samples
    from surrogate_nmpc.surrogates.training import TrainingConfig

    plant = NonIsothermalPFRPlant()
    config = TrainingConfig(state_ranges={"T": (305.0, 310.0)}, input_ranges={"F": (2.0, 3.0)})
    box = config.box(plant)
    for sampler in (uniform_samples, level_mix_samples):
        x, u = sampler(plant, 500, torch.Generator().manual_seed(0), box=box)
        assert 305.0 <= x[:, 1].min() and x[:, 1].max() <= 310.0  # every node of T
        assert 0.2 <= x[:, 0].min() and x[:, 0].max() <= 1.9 and x[:, 0].max() > 1.5  # C keeps its bounds
        assert 2.0 <= u[:, 1].min() and u[:, 1].max() <= 3.0 and u[:, 3].min() < 305.0

    from argparse import Namespace

    from surrogate_nmpc.cli.surrogate_options import sampling_ranges

    ranges = tmp_path / "ranges.toml"
    ranges.write_text("[sampling.state]\nT = [305, 310]\nC = [0.5, 1.0]\n[sampling.input]\nF = [2, 3]\n")
    args = Namespace(ranges=str(ranges), state_range=["C=0.3,0.4"], input_range=None)
    assert sampling_ranges(args) == {
        "state_ranges": {"T": [305, 310], "C": (0.3, 0.4)},
        "input_ranges": {"F": [2, 3]},
    }


PLUGGED_PLANT = """
from surrogate_nmpc import hookimpl
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant


class PluggedPlant(IsothermalPFRPlant):
    NAME = "plugged-b1"
    MODELS = "plugged_models"


@hookimpl
def surrogate_nmpc_register_plants():
    return [PluggedPlant]
"""


def test_a_plugin_shipped_model_is_found_by_name(tmp_path):
    """A plugin's trained model in the plant's MODELS folder, beside its module, is the one `--surrogate
    pinn` loads with no model file given, in a real installed-looking plugin."""
    import os
    import subprocess

    from surrogate_nmpc.surrogates.model_file import save_model

    site = tmp_path / "site"
    site.mkdir()
    fake_distribution(site, "plugged", "plugged_plant", PLUGGED_PLANT)

    class PluggedPlant(IsothermalPFRPlant):  # the same plant, to write its model
        NAME = "plugged-b1"

    save_model(
        site / "plugged_models" / "plugged-b1-pinn",
        "pinn",
        tiny_network(PluggedPlant(), "pinn"),
        PluggedPlant(),
        training={},
        losses={},
    )

    def validate(*argv):  # in a fresh process, which finds the plugin as an installed one
        return subprocess.run(
            [sys.executable, "-m", "surrogate_nmpc.cli", "validate-surrogate", "plugged-b1", *argv],
            capture_output=True,
            text=True,
            env={**os.environ, "PYTHONPATH": pythonpath_with(site)},
        )

    proc = validate("--surrogate", "pinn", "--samples", "10", "--rollouts", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["model"] == str(site / "plugged_models" / "plugged-b1-pinn.json")
    proc = validate("--surrogate", "picnn")
    assert proc.returncode == 2 and f"none in {site / 'plugged_models'} or " in proc.stderr, proc.stderr


def test_a_device_torch_cannot_use_is_refused_in_one_line():
    """The one check behind training's and EFE's `device`: cpu passes; cuda without CUDA and a
    name torch does not know are refused with what was asked for."""
    import torch

    from surrogate_nmpc.surrogates.device import torch_device

    assert torch_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(
            ConfigError, match="^device 'cuda:0': this torch build has no CUDA device available$"
        ):
            torch_device("cuda:0")
    with pytest.raises(ConfigError, match="^device 'gpu': not a torch device"):
        torch_device("gpu")
