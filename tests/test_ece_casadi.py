"""ECE on casadi-ipopt as CasADi MX, and EFE's casadi evaluator: formulations that match the network,
derivatives equal to torch's, closed loops that agree with the Pyomo and torch ones."""

import numpy as np
import pytest
from conftest import needs, random_horizon_point, read_jsonl, steps_array

from surrogate_nmpc import build
from surrogate_nmpc.errors import ConfigError, FormulationMismatchError
from surrogate_nmpc.networks.activations import NAMES

pytestmark = needs("torch", "safetensors", "casadi", "omlt")

SHORT = {"prediction_horizon": 4, "control_horizon": 2}


def bound(plant_name, surrogate_name):
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = registry.get("plant", plant_name).cls()
    surrogate = registry.get("surrogate", surrogate_name).cls()
    surrogate.bind(plant)
    return registry, plant, surrogate


def check_matrix(plant_name, surrogate_name, embedding_name, patch=None):
    """Run the MX formulation's check on its own (a casadi-ipopt build runs it before the first solve)."""
    from surrogate_nmpc.embeddings.ece import SCALED_INPUT_BOUND
    from surrogate_nmpc.embeddings.ece_casadi import CasadiECEFormulation

    registry, plant, surrogate = bound(plant_name, surrogate_name)
    embedding = registry.get("embedding", embedding_name).cls()
    formulation = CasadiECEFormulation(
        surrogate.description(), embedding.FULL_SPACE, True, embedding.NAME, SCALED_INPUT_BOUND
    )
    if patch:
        patch(formulation)
    embedding.check_matrix(plant, surrogate, formulation)


@pytest.mark.parametrize("embedding", ["ece-fs", "ece-rs"])
@pytest.mark.parametrize("surrogate", ["pinn", "picnn"])
def test_mx_formulation_check_passes_for_the_shipped_models(surrogate, embedding):
    check_matrix("b1", surrogate, embedding)  # raises FormulationMismatchError otherwise


@pytest.mark.parametrize("embedding", ["ece-fs", "ece-rs"])
def test_mx_formulation_check_names_the_layer_of_a_patched_weight(embedding):
    def patch_layer_3(formulation):
        network = formulation.network
        network.weights[2] = network.matrix(1.01 * network.layers[2].weight)

    with pytest.raises(FormulationMismatchError, match=rf"{embedding}: layer 3 of 7 \(24 -> 24, tanh\)"):
        check_matrix("b1", "pinn", embedding, patch_layer_3)


def test_an_exact_relu_in_full_space_on_casadi_is_a_complementarity_of_equalities_and_bounds():
    """kinks = "exact": each hidden neuron gets p, s, t beside ẑ and z (p - ẑ - s = 0, p s + t = 0,
    all three nonnegative), whose forward-pass values satisfy every row and bound."""
    from dataclasses import replace

    from surrogate_nmpc.embeddings.ece_casadi import CasadiECEFormulation
    from surrogate_nmpc.networks.activations import Activation

    _, _, surrogate = bound("b1", "pinn")
    description = surrogate.description()
    layers = tuple(
        replace(layer, activation=layer.activation and Activation("relu")) for layer in description.layers
    )
    relu = replace(description, layers=layers)
    full = CasadiECEFormulation(relu, True, True, "ece-fs", 1.5)
    hidden = [layer.weight.shape[0] for layer in relu.layers[:-1]]
    assert full.complementary == [True] * len(hidden) and full.n_auxiliary == 5 * sum(hidden)
    x, u = np.full((2, 1, 10), 0.5), np.full((2, 2), 0.5)
    lower, upper = full.bounds()
    values = full.values(x, u)
    assert (values >= lower - 1e-12).all() and (values <= upper + 1e-12).all()
    assert max(full.layer_gaps(x, u, relu.evaluate(x, u))) < 1e-12
    assert CasadiECEFormulation(relu, False, True, "ece-rs", 1.5).n_auxiliary == 0  # reduced space: abs()


@pytest.mark.parametrize("surrogate", ["pinn", "picnn"])
def test_casadi_evaluator_derivatives_equal_the_torch_ones(surrogate):
    """EFE's compiled CasADi Functions give the residuals, Jacobian and Hessian of the torch path."""
    from surrogate_nmpc.embeddings.efe import EFEEmbedding, HorizonEquations, NetworkEquations
    from surrogate_nmpc.networks.casadi_eval import MXNetwork

    _, plant, sur = bound("b1", surrogate)
    steps, moves = 5, 2
    torch_eq = HorizonEquations(EFEEmbedding().derivatives(plant, sur), steps, moves)
    mx_eq = NetworkEquations(MXNetwork(sur.description()), steps, moves)
    y = random_horizon_point(plant, steps, moves)
    rng = np.random.default_rng(1)
    lam = rng.normal(size=torch_eq.n_equations)

    def dense(structure, values, n_rows):
        out = np.zeros((n_rows, len(y)))
        np.add.at(out, structure, values)
        return out

    np.testing.assert_allclose(mx_eq.residuals(y), torch_eq.residuals(y), rtol=0, atol=1e-10)
    for eq_a, eq_b in ((mx_eq, torch_eq),):
        np.testing.assert_allclose(
            dense(eq_a.jacobian_structure(), eq_a.jacobian(y), eq_a.n_equations),
            dense(eq_b.jacobian_structure(), eq_b.jacobian(y), eq_b.n_equations),
            rtol=0,
            atol=1e-10,
        )
        np.testing.assert_allclose(
            dense(eq_a.hessian_structure(), eq_a.hessian(y, lam), len(y)),
            dense(eq_b.hessian_structure(), eq_b.hessian(y, lam), len(y)),
            rtol=0,
            atol=1e-10,
        )
    rows, cols = mx_eq.hessian_structure()
    assert np.all(rows >= cols)  # the lower triangle, as the grey boxes read it


def test_casadi_evaluator_takes_no_dense_derivatives_option():
    with pytest.raises(ConfigError, match="derivatives = 'dense' is a torch evaluator option"):
        build(
            {
                "plant": "b1",
                "surrogate": "pinn",
                "embedding": {"name": "efe", "options": {"evaluator": "casadi", "derivatives": "dense"}},
                "backend": "casadi-ipopt",
            }
        )


def test_ece_refuses_a_backend_with_neither_pyomo_nor_matrix_equations():
    from surrogate_nmpc.embeddings.ece import ECEReducedSpace

    backend = type("Backend", (), {"NAME": "mine", "PROVIDES": frozenset({"algebraic-nlp"})})
    assert "provides pyomo or matrix-equations" in ECEReducedSpace.refusal({"backend": backend})


def _loop(embedding, backend, tmp_path, options=None, steps=2):
    loop = build(
        {
            "plant": {"name": "b1", "options": SHORT},
            "surrogate": "pinn",
            "embedding": {"name": embedding, "options": options or {}},
            "backend": {"name": backend, "options": {"tol": 1e-10}},
            "steps": steps,
        }
    )
    summary = loop.run(tmp_path / f"{embedding}-{backend}-{len(options or {})}")
    assert summary["n_failed"] == 0, (embedding, backend)
    return loop, steps_array(
        read_jsonl(tmp_path / f"{embedding}-{backend}-{len(options or {})}" / "steps.jsonl"), "u"
    )


def test_mx_closed_loops_agree_with_efe(tmp_path):
    """ECE-FS, ECE-RS and EFE's casadi evaluator on casadi-ipopt apply EFE's (torch) inputs; ECE-RS has
    no variables of its own, ECE-FS one ẑ and one z per hidden neuron and step."""
    pytest.importorskip("cyipopt")
    reference_loop, reference = _loop("efe", "casadi-ipopt", tmp_path)
    u_lo, u_hi = reference_loop.plant.input_bounds()
    P, M, n_x, n_u = 4, 2, 10, 2
    for embedding, backend, options in [
        ("ece-rs", "casadi-ipopt", None),
        ("ece-fs", "casadi-ipopt", None),
        ("efe", "casadi-ipopt", {"evaluator": "casadi"}),
        ("efe", "pyomo-cyipopt", {"evaluator": "casadi"}),
    ]:
        loop, u = _loop(embedding, backend, tmp_path, options)
        assert np.abs(u - reference).max() / (u_hi - u_lo).min() < 1e-5, (embedding, backend)
        hidden = [layer.weight.shape[0] for layer in loop.experiment.surrogate.description().layers[:-1]]
        per_step = 2 * sum(hidden) if embedding == "ece-fs" else 0
        assert loop.problem.n_variables == (P + 1) * n_x + M * n_u + P * per_step
        assert loop.problem.n_constraints == loop.problem.n_variables - M * n_u


@pytest.mark.parametrize("activation", NAMES)
def test_mx_formulation_check_passes_for_every_activation(activation):
    """`Activation.casadi` of each activation against the numpy forward pass, layer by layer (B1's PINN
    weights with that activation; the reference is that network's numpy description)."""
    from dataclasses import replace

    from surrogate_nmpc.embeddings.ece import ECEFullSpace, ECEReducedSpace
    from surrogate_nmpc.embeddings.ece_casadi import CasadiECEFormulation
    from surrogate_nmpc.networks.activations import Activation

    _, plant, surrogate = bound("b1", "pinn")
    description = surrogate.description()
    exact = Activation(activation)
    for act in {exact, exact.smoothed(20.0)}:  # a kinked one also smoothed
        layers = tuple(replace(layer, activation=layer.activation and act) for layer in description.layers)
        changed = replace(description, layers=layers)
        network = type(
            "Network",
            (),
            {"predict": staticmethod(changed.evaluate), "description": staticmethod(lambda: changed)},
        )
        for embedding in (ECEReducedSpace(), ECEFullSpace()):
            formulation = CasadiECEFormulation(changed, embedding.FULL_SPACE, True, embedding.NAME, 1.5)
            embedding.check_matrix(plant, network, formulation)
