"""ECE with every activation: both formulations match the network, the check catches a wrong one,
and a ReLU network's full- and reduced-space closed loops agree."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import needs, read_jsonl, steps_array

from surrogate_nmpc import build
from surrogate_nmpc.errors import FormulationMismatchError
from surrogate_nmpc.networks import smoothing
from surrogate_nmpc.networks.activations import KINKED, NAMES, Activation
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant

pytestmark = needs("torch", "safetensors", "pyomo", "casadi", "cyipopt", "omlt")

EMBEDDINGS = ("ece-fs", "ece-rs")
SHORT = {"prediction_horizon": 4, "control_horizon": 2}


def model_file(folder, activation, trained=False):
    """A 2 x 8 FNN of `activation` for Benchmark 1 as a model file: its initial random weights, or
    (`trained`) after a second of physics-informed training (an untrained ReLU network may make
    the NMPC ill-posed)."""
    import torch

    from surrogate_nmpc.networks.description import Scaling
    from surrogate_nmpc.surrogates.architecture import FNNArchitecture
    from surrogate_nmpc.surrogates.model_file import save_model
    from surrogate_nmpc.surrogates.network import SurrogateNetwork
    from surrogate_nmpc.surrogates.training import TrainingConfig, train

    plant = IsothermalPFRPlant()
    architecture = FNNArchitecture(hidden_layers=2, width=8, activation=activation)
    if trained:
        config = TrainingConfig(samples=4000, epochs=30, batch_size=200, lr_step=10)
        network = train(plant, architecture, config).network
    else:
        torch.manual_seed(0)
        network = SurrogateNetwork(architecture, plant.state_shape, plant.n_inputs, Scaling.from_plant(plant))
    _, meta = save_model(folder / f"b1-{activation}", "pinn", network, plant, training={}, losses={})
    return meta


def check(embedding_name, model, sharpness=None):
    """Run an embedding's formulation check on the pinn surrogate of `model` (its kinks smoothed at
    `sharpness`, where given)."""
    from surrogate_nmpc.embeddings import ece
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = IsothermalPFRPlant()
    cls = registry.get("surrogate", "pinn").cls
    surrogate = cls(cls.Config(model=str(model)))
    surrogate.bind(plant)
    embedding = registry.get("embedding", embedding_name).cls()
    description = surrogate.description().dense_equivalent()
    if sharpness is not None:
        description = smoothing.smoothed(description, sharpness)
    formulation = ece.ECEFormulation(description, embedding.FULL_SPACE, embedding.config.initialize)
    embedding.check(plant, surrogate, formulation)


@pytest.mark.parametrize("embedding", EMBEDDINGS)
@pytest.mark.parametrize("activation", [name for name in NAMES if Activation(name).in_pyomo])
def test_formulation_check_passes_for_every_activation(tmp_path, activation, embedding):
    check(embedding, model_file(tmp_path, activation))  # raises FormulationMismatchError otherwise


@pytest.mark.parametrize("embedding", EMBEDDINGS)
@pytest.mark.parametrize("activation", sorted(KINKED))
def test_formulation_check_passes_for_every_smoothed_kink(tmp_path, activation, embedding):
    """The smoothed forms are what Pyomo is given by default: each written as the numpy forward pass."""
    check(embedding, model_file(tmp_path, activation), sharpness=20.0)


@pytest.mark.parametrize("embedding", EMBEDDINGS)
def test_gelu_is_refused_on_pyomo_in_one_line_for_want_of_erf(tmp_path, embedding):
    from surrogate_nmpc.errors import UnsupportedNetworkError

    config = {
        "plant": {"name": "b1", "options": SHORT},
        "surrogate": {"name": "pinn", "options": {"model": str(model_file(tmp_path, "gelu"))}},
        "embedding": embedding,
        "backend": "pyomo-cyipopt",
    }
    with pytest.raises(UnsupportedNetworkError, match=r"layer 1 uses gelu, which has no Pyomo expression"):
        build(config)


@pytest.mark.parametrize("embedding", EMBEDDINGS)
@pytest.mark.parametrize("activation, wrong", [("leaky_relu", 0.02), ("elu", 0.5)])
def test_formulation_check_catches_another_alpha(tmp_path, monkeypatch, activation, wrong, embedding):
    """Build the formulation with an alpha other than the network's: layer 1 is named."""
    from surrogate_nmpc.embeddings import ece

    original = ece.omlt_network

    def with_alpha(description, input_bound):
        layers = tuple(
            replace(layer, activation=layer.activation and replace(layer.activation, alpha=wrong))
            for layer in description.layers
        )
        return original(replace(description, layers=layers), input_bound)

    model = model_file(tmp_path, activation)
    monkeypatch.setattr(ece, "omlt_network", with_alpha)
    with pytest.raises(
        FormulationMismatchError, match=rf"layer 1 of 3 \(12 -> 8, {activation}\(alpha={wrong:g}\)\)"
    ):
        check(embedding, model)


def test_formulation_check_catches_a_wrong_complementarity(tmp_path, monkeypatch):
    """A full space whose p - ẑ >= 0 lost its sign: only its inequality fails at the forward pass."""
    import pyomo.environ as pyo

    from surrogate_nmpc.networks import omlt_writer

    original = omlt_writer.activation_constraint

    def with_p_below_zhat(activations):
        constrain = original(activations)

        def wrong(net_block, net, layer_block, layer):
            constrain(net_block, net, layer_block, layer)
            layer_block.del_component("p_above_zhat")
            layer_block.p_above_zhat = pyo.Constraint(
                layer.output_indexes, rule=lambda b, *j: b.zhat[j] - b.p[j] >= 0
            )

        return wrong

    model = model_file(tmp_path, "relu")
    monkeypatch.setattr(omlt_writer, "activation_constraint", with_p_below_zhat)
    with pytest.raises(FormulationMismatchError, match=r"layer 1 of 3 \(12 -> 8, relu\)"):
        check("ece-fs", model)


def test_formulation_check_catches_a_bound_the_forward_pass_leaves(tmp_path, monkeypatch):
    """silu is not monotone: bounds taken at the ends of ẑ's interval cut off its minimum."""
    from surrogate_nmpc.networks.activations import Activation

    model = model_file(tmp_path, "silu")
    monkeypatch.setattr(Activation, "interval", lambda self, lo, hi: (self.numpy(lo), self.numpy(hi)))
    with pytest.raises(FormulationMismatchError, match=r"layer \d of 3 \(12 -> 8, silu\)"):
        check("ece-fs", model)


def test_relu_closed_loops_of_full_and_reduced_space_agree(tmp_path):
    """Both embeddings of a briefly trained ReLU network with its kinks kept exact (`kinks = "exact"`)
    solve every step and apply the same inputs, and so does the full space on casadi-ipopt. Full space
    adds a variable p = max(ẑ, 0) per hidden neuron, held by two inequalities (the complementarity)
    instead of an equality; on casadi-ipopt by equalities and bounds of p and two slacks."""
    model = model_file(tmp_path, "relu", trained=True)
    u_lo, u_hi = IsothermalPFRPlant().input_bounds()
    inputs = {}
    for embedding, backend in [*((e, "pyomo-cyipopt") for e in EMBEDDINGS), ("ece-fs", "casadi-ipopt")]:
        loop = build(
            {
                "plant": {"name": "b1", "options": SHORT},
                "surrogate": {"name": "pinn", "options": {"model": str(model)}},
                "embedding": {"name": embedding, "options": {"kinks": "exact"}},
                "backend": {"name": backend, "options": {"tol": 1e-10}},
                "steps": 3,
            }
        )
        summary = loop.run(tmp_path / f"{embedding}-{backend}")
        records = read_jsonl(tmp_path / f"{embedding}-{backend}" / "steps.jsonl")
        assert summary["n_failed"] == 0 and {r["status"] for r in records} == {"optimal"}, embedding
        inputs[embedding if backend == "pyomo-cyipopt" else "casadi"] = steps_array(records, "u")
        if embedding == "ece-fs" and backend == "pyomo-cyipopt":
            P, M, n_in, n_out, hidden = 4, 2, 12, 10, 16
            per_step = 3 * n_in + 2 * (hidden + n_out) + 2 * n_out + hidden
            assert summary["n_variables"] == (P + 1) * n_out + M * 2 + P * per_step
            # every variable but the moves and the p has its equality; each p has two inequalities
            assert summary["n_constraints"] == summary["n_variables"] - M * 2 - P * hidden + P * 2 * hidden
    for other in ("ece-rs", "casadi"):  # the casadi full space holds the kinks in equalities and bounds
        assert np.abs(inputs["ece-fs"] - inputs[other]).max() / (u_hi - u_lo).min() < 1e-6, other
