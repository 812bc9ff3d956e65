"""ECE with a skip connection from the network input (`Layer.input_weight`): both formulations add
W_in times the scaled input to a layer's pre-activation, the check catches one that leaves it out,
and the full- and reduced-space closed loops of a network with one agree."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import needs, read_jsonl, steps_array

from surrogate_nmpc import build
from surrogate_nmpc.errors import FormulationMismatchError
from surrogate_nmpc.interfaces.surrogate import batched
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant

pytestmark = needs("torch", "safetensors", "pyomo", "casadi", "cyipopt", "omlt")

EMBEDDINGS = ("ece-fs", "ece-rs")
PLANT = IsothermalPFRPlant()
N_IN = 10 + 2  # the flat network input of Benchmark 1: 10 nodes of one field, 2 inputs


def sparse_random(rng, shape, scale):
    """Random weights with about a third of them zero (the formulations write nonzero ones only)."""
    weight = scale * rng.standard_normal(shape)
    weight[rng.random(shape) < 1 / 3] = 0.0
    return weight


def hand_made_description(seed=0):
    """A flat 12 -> 8 tanh -> 8 relu -> 6 tanh -> 10 network for Benchmark 1 whose second and last
    layers also take the scaled network input."""
    from surrogate_nmpc.networks.activations import Activation
    from surrogate_nmpc.networks.description import Layer, NetworkDescription, Scaling

    rng = np.random.default_rng(seed)
    sizes = [N_IN, 8, 8, 6, 10]
    activations = [Activation("tanh"), Activation("relu"), Activation("tanh"), None]
    skips = {1, 3}
    layers = tuple(
        Layer(
            "dense",
            sparse_random(rng, (n_out, n_in), 0.5),
            0.1 * rng.standard_normal(n_out),
            activation,
            input_weight=sparse_random(rng, (n_out, N_IN), 0.5) if i in skips else None,
        )
        for i, (n_in, n_out, activation) in enumerate(zip(sizes, sizes[1:], activations))
    )
    return NetworkDescription("flat", PLANT.state_shape, PLANT.n_inputs, layers, Scaling.from_plant(PLANT))


class DescribedSurrogate:
    """What the formulation check asks of a surrogate: `predict`, here the description's own forward pass."""

    NAME = "described"

    def __init__(self, description):
        self.described = description

    def predict(self, x, u):
        x, u, batch = batched("described", x, u, PLANT.state_shape, PLANT.n_inputs)
        return self.described.evaluate(x, u).reshape(*batch, *PLANT.state_shape)

    def description(self):
        return self.described


def check(embedding_name, description):
    from surrogate_nmpc.embeddings import ece
    from surrogate_nmpc.plugins import load_registry

    embedding = load_registry().get("embedding", embedding_name).cls()
    formulation = ece.ECEFormulation(description, embedding.FULL_SPACE, embedding.config.initialize)
    embedding.check(PLANT, DescribedSurrogate(description), formulation)
    return formulation


def test_the_forward_pass_is_the_descriptions():
    from surrogate_nmpc.embeddings import ece

    description = hand_made_description()
    rng = np.random.default_rng(1)
    x = rng.uniform(*PLANT.state_bounds(), (4, *PLANT.state_shape))
    u = rng.uniform(*PLANT.input_bounds(), (4, PLANT.n_inputs))
    _, _, layers = ece.ECEFormulation(description, True, True).forward(x, u)
    out = description.scaling.unscale_x(layers[-1][1].reshape(4, *PLANT.state_shape))
    np.testing.assert_allclose(out, description.evaluate(x, u), rtol=0, atol=1e-12)


@pytest.mark.parametrize("embedding", EMBEDDINGS)
def test_formulation_check_passes_with_input_weights(embedding):
    formulation = check(embedding, hand_made_description())  # raises FormulationMismatchError otherwise
    assert len(formulation.input_weights) == 2


def test_full_space_bounds_include_the_input_term():
    """Every pre-activation at the forward pass lies inside the interval bounds of its zhat, here for
    inputs up to the scaled input bound (the measured state may leave the training box)."""
    import pyomo.environ as pyo
    from omlt import OmltBlock

    from surrogate_nmpc.embeddings import ece

    description = hand_made_description()
    formulation = ece.ECEFormulation(description, True, True)
    m = pyo.ConcreteModel()
    m.block = OmltBlock()
    m.block.build_formulation(formulation.omlt_formulation())
    rng = np.random.default_rng(2)
    # network inputs r0 anywhere in [-1.5, 1.5]: the physical values that scale to them
    r0 = rng.uniform(-ece.SCALED_INPUT_BOUND, ece.SCALED_INPUT_BOUND, (200, N_IN))
    r0[:4] = np.sign(r0[:4]) * ece.SCALED_INPUT_BOUND  # corners
    s = description.scaling
    from surrogate_nmpc.networks.description import from_unit

    x = from_unit(r0[:, :10], s.x_lo.ravel(), s.x_hi.ravel()).reshape(-1, *PLANT.state_shape)
    u = from_unit(r0[:, 10:], s.u_lo, s.u_hi)
    _, _, layers = formulation.forward(x, u)
    for layer, (pre, _) in zip(list(formulation.net.layers)[1:], layers):
        zhat = m.block.layer[id(layer)].zhat
        lo = np.array([zhat[j].lb for j in range(pre.shape[1])])
        hi = np.array([zhat[j].ub for j in range(pre.shape[1])])
        assert (pre >= lo - 1e-12).all() and (pre <= hi + 1e-12).all()


@pytest.mark.parametrize("embedding", EMBEDDINGS)
def test_formulation_check_catches_a_missing_input_weight(monkeypatch, embedding):
    """Build the formulation with the input weights zeroed (the description, and so the forward pass,
    keeps them): the first layer that has one is named."""
    from surrogate_nmpc.embeddings import ece

    original = ece.omlt_network

    def without_input_weights(description, input_bound):
        net, activations, input_weights = original(description, input_bound)
        return net, activations, {k: np.zeros_like(w) for k, w in input_weights.items()}

    monkeypatch.setattr(ece, "omlt_network", without_input_weights)
    with pytest.raises(FormulationMismatchError, match=r"layer 2 of 4 \(8 \+ 12 from the input -> 8, relu\)"):
        check(embedding, hand_made_description())


def test_reduced_space_size_counts_the_input_weights():
    from surrogate_nmpc.embeddings.ece import ECEReducedSpace
    from surrogate_nmpc.errors import ProblemTooLargeError

    description = hand_made_description()
    weights = sum(
        np.count_nonzero(layer.weight)
        + (0 if layer.input_weight is None else np.count_nonzero(layer.input_weight))
        for layer in description.layers
    )
    surrogate = DescribedSurrogate(description)
    ECEReducedSpace(ECEReducedSpace.Config(max_hessian_terms=weights * N_IN)).refuse_if_too_large(
        description, surrogate, 1
    )
    embedding = ECEReducedSpace(ECEReducedSpace.Config(max_hessian_terms=weights * N_IN - 1))
    with pytest.raises(ProblemTooLargeError, match=rf"{weights} nonzero weights"):
        embedding.refuse_if_too_large(description, surrogate, 1)


def pinn_with_a_skip_connection():
    """The shipped pinn of Benchmark 1 with a small input weight added to its last layer, as a surrogate
    whose `predict` is that description's forward pass (the registered pinn's subclass, so `build` takes it)."""
    from surrogate_nmpc.surrogates.neural import PINNSurrogate

    class SkipPINN(PINNSurrogate):
        def bind(self, plant):
            super().bind(plant)
            described = super().description()
            last = described.layers[-1]
            input_weight = sparse_random(np.random.default_rng(3), (last.weight.shape[0], N_IN), 1e-3)
            self.described = replace(
                described, layers=(*described.layers[:-1], replace(last, input_weight=input_weight))
            )

        def predict(self, x, u):
            x, u, batch = batched(self.NAME, x, u, PLANT.state_shape, PLANT.n_inputs)
            return self.described.evaluate(x, u).reshape(*batch, *PLANT.state_shape)

        def description(self):
            return self.described

    return SkipPINN()


def test_closed_loops_with_an_input_skip_of_full_and_reduced_space_agree(tmp_path):
    u_lo, u_hi = PLANT.input_bounds()
    inputs = {}
    for embedding in EMBEDDINGS:
        surrogate = pinn_with_a_skip_connection()
        loop = build(
            {
                "plant": {"name": "b1", "options": {"prediction_horizon": 2, "control_horizon": 1}},
                "embedding": embedding,
                "backend": "pyomo-cyipopt",
                "steps": 3,
            },
            surrogate=surrogate,
        )
        assert loop.experiment.surrogate.description().layers[-1].input_weight is not None
        summary = loop.run(tmp_path / embedding)
        records = read_jsonl(tmp_path / embedding / "steps.jsonl")
        assert summary["n_failed"] == 0 and {r["status"] for r in records} == {"optimal"}, embedding
        inputs[embedding] = steps_array(records, "u")
    gap = np.abs(inputs["ece-fs"] - inputs["ece-rs"]).max() / (u_hi - u_lo).min()
    assert gap < 1e-4


def test_reduced_space_default_limit_is_what_fits_in_the_available_memory(monkeypatch):
    """Issue 17: the fixed 1e8 let 7.0e7 terms through to a build that died with std::bad_alloc."""
    from surrogate_nmpc.embeddings import ece
    from surrogate_nmpc.errors import ProblemTooLargeError

    description = hand_made_description()
    surrogate = DescribedSurrogate(description)
    weights = sum(
        np.count_nonzero(layer.weight)
        + (0 if layer.input_weight is None else np.count_nonzero(layer.input_weight))
        for layer in description.layers
    )
    embedding = ece.ECEReducedSpace(ece.ECEReducedSpace.Config())
    assert embedding.config.max_hessian_terms is None
    # memory for exactly 100 steps' Hessian at the measured bytes per term, of which the limit takes 80 %
    fits = 100 * weights * N_IN * ece.BYTES_PER_HESSIAN_TERM / ece.HESSIAN_MEMORY_SHARE
    monkeypatch.setattr(ece, "available_memory_bytes", lambda: fits)
    embedding.refuse_if_too_large(description, surrogate, 100)
    with pytest.raises(
        ProblemTooLargeError, match=r"80% of the .* GiB available; set max_hessian_terms"
    ) as refused:
        embedding.refuse_if_too_large(description, surrogate, 101)
    assert len(str(refused.value).splitlines()) == 1
    # where the platform says nothing, 16 GiB is assumed; a limit that is set is the limit
    monkeypatch.setattr(ece, "available_memory_bytes", lambda: None)
    assert embedding.hessian_term_limit()[0] == pytest.approx(0.8 * 16 * 2**30 / ece.BYTES_PER_HESSIAN_TERM)
    assert (
        ece.ECEReducedSpace(ece.ECEReducedSpace.Config(max_hessian_terms=5.0)).hessian_term_limit()[0] == 5.0
    )
