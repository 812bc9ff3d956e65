"""Surrogate embeddings: formulations that match the network, exact EFE derivatives, agreeing closed loops."""

import numpy as np
import pytest
from conftest import needs, random_horizon_point, read_jsonl, steps_array

from surrogate_nmpc import build
from surrogate_nmpc.errors import ConfigError, FormulationMismatchError, IncompatibleCombinationError

pytestmark = needs("torch", "safetensors", "pyomo", "casadi", "cyipopt", "omlt")


SHORT = {"prediction_horizon": 4, "control_horizon": 2}  # a short horizon keeps OMLT builds quick


def loop_for(plant, surrogate, embedding, backend, steps=1, plant_options=SHORT, **options):
    return build(
        {
            "plant": {"name": plant, "options": plant_options},
            "surrogate": surrogate,
            "embedding": {"name": embedding, "options": options},
            "backend": backend,
            "steps": steps,
        }
    )


# ---- the formulation check ------------------------------------------------------------------
def check_formulation(plant_name, surrogate_name, embedding_name):
    """Run an embedding's formulation check on its own (the build runs it before the first solve)."""
    from surrogate_nmpc.embeddings import ece
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = registry.get("plant", plant_name).cls()
    surrogate = registry.get("surrogate", surrogate_name).cls()
    surrogate.bind(plant)
    embedding = registry.get("embedding", embedding_name).cls()
    formulation = ece.ECEFormulation(
        surrogate.description().dense_equivalent(), embedding.FULL_SPACE, embedding.config.initialize
    )
    embedding.check(plant, surrogate, formulation)


@pytest.mark.parametrize("embedding", ["ece-fs", "ece-rs"])
@pytest.mark.parametrize("plant, surrogate", [("b1", "pinn"), ("b1", "picnn"), ("b3", "picnn")])
def test_formulation_check_passes_for_the_shipped_models(plant, surrogate, embedding):
    check_formulation(plant, surrogate, embedding)  # raises FormulationMismatchError otherwise


def test_formulation_check_catches_a_dropped_bias(monkeypatch):
    """Build the formulation from layers whose biases went missing (what OMLT's ConvLayer2D does) and check it."""
    from surrogate_nmpc.embeddings import ece

    original = ece.omlt_network

    def without_bias_in_layer_2(description, input_bound):
        from dataclasses import replace

        layers = list(description.layers)
        layers[1] = replace(layers[1], bias=np.zeros_like(layers[1].bias))
        return original(replace(description, layers=tuple(layers)), input_bound)

    monkeypatch.setattr(ece, "omlt_network", without_bias_in_layer_2)
    for embedding in ("ece-fs", "ece-rs"):
        with pytest.raises(FormulationMismatchError, match=r"layer 2 of \d+"):
            check_formulation("b1", "pinn", embedding)


def test_formulation_check_can_be_switched_off(monkeypatch):
    from surrogate_nmpc.embeddings import ece

    monkeypatch.setattr(ece.OMLTEmbedding, "check", lambda *a: pytest.fail("the check ran"))
    loop_for("b1", "pinn", "ece-rs", "pyomo-cyipopt", check_formulation=False, check_points=1)


def test_reduced_space_refuses_a_network_whose_symbolic_hessian_cannot_fit():
    """B3's PICNN at P = 30 (the measured run reached 21 GB at P = 2) stops at once with the numbers and
    the way out; the limit is an option, and B1's PINN under a tiny one is refused too."""
    from surrogate_nmpc.errors import ProblemTooLargeError

    with pytest.raises(
        ProblemTooLargeError,
        match=r"30 steps of 710,752 nonzero weights over 253 inputs .* 5.4e\+09 terms.* ece-fs",
    ):
        loop_for("b3", "picnn", "ece-rs", "pyomo-cyipopt", plant_options={})
    with pytest.raises(ProblemTooLargeError, match="4 steps of 3,408 nonzero weights over 12 inputs"):
        loop_for("b1", "pinn", "ece-rs", "pyomo-cyipopt", max_hessian_terms=1e4)


def test_auxiliary_variables_start_at_a_forward_pass():
    """With initialization, the first guess satisfies every OMLT constraint; without it, it does not."""
    loop = loop_for("b1", "pinn", "ece-fs", "pyomo-cyipopt")
    plant = loop.plant
    guess = loop.problem.initial_guess(plant.initial_state(), plant.initial_input())
    compiled = loop.problem.nlp.compiled
    w = np.concatenate([guess.x.ravel(), guess.u.ravel(), guess.extra["ece_aux"].ravel()])
    assert len(w) == compiled.n
    builder = loop.problem.nlp.builder
    builder.set_parameters(
        {"x0": plant.initial_state(), "setpoint": plant.setpoint(0), "u_previous": plant.initial_input()}
    )
    assert np.abs(compiled.constraints(w, compiled.parameter_values())).max() < 1e-8
    cold = loop_for("b1", "pinn", "ece-fs", "pyomo-cyipopt", initialize=False)
    assert "ece_aux" not in cold.problem.initial_guess(plant.initial_state(), plant.initial_input()).extra


# ---- EFE derivatives --------------------------------------------------------------------------
def assert_derivatives_match(plant, surrogate, steps=6, moves=3):
    """The efe embedding's structured Jacobian and Hessian of the horizon's equations equal the dense
    torch.func ones and central finite differences, at a random point inside the training box."""
    from surrogate_nmpc.embeddings.efe import EFEEmbedding, HorizonEquations

    d = EFEEmbedding().derivatives(plant, surrogate)
    structured, dense = HorizonEquations(d, steps, moves), HorizonEquations(d, steps, moves, dense=True)
    y = random_horizon_point(plant, steps, moves)
    rng = np.random.default_rng(1)
    lam = rng.normal(size=structured.n_equations)
    np.testing.assert_allclose(structured.jacobian(y), dense.jacobian(y), rtol=0, atol=1e-10)
    np.testing.assert_allclose(structured.hessian(y, lam), dense.hessian(y, lam), rtol=0, atol=1e-10)

    rows, cols = structured.jacobian_structure()
    jac = np.zeros((structured.n_equations, structured.n_inputs))
    np.add.at(jac, (rows, cols), structured.jacobian(y))
    h = 1e-6
    fd = np.stack(
        [
            (structured.residuals(y + h * e) - structured.residuals(y - h * e)) / (2 * h)
            for e in np.eye(len(y))
        ],
        axis=1,
    )
    np.testing.assert_allclose(jac, fd, atol=1e-6)

    def gradient(v):
        j = np.zeros_like(jac)
        np.add.at(j, (rows, cols), structured.jacobian(v))
        return j.T @ lam

    hess = np.zeros((len(y), len(y)))
    np.add.at(hess, structured.hessian_structure(), structured.hessian(y, lam))
    hess = hess + np.tril(hess, -1).T
    fd_hess = np.stack(
        [(gradient(y + h * e) - gradient(y - h * e)) / (2 * h) for e in np.eye(len(y))], axis=1
    )
    np.testing.assert_allclose(hess, fd_hess, atol=1e-6)


@pytest.mark.parametrize("surrogate", ["pinn", "picnn"])
def test_structured_derivatives_equal_dense_and_finite_differences(surrogate):
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = registry.get("plant", "b1").cls()
    sur = registry.get("surrogate", surrogate).cls()
    sur.bind(plant)
    assert_derivatives_match(plant, sur)


def test_structured_derivatives_equal_dense_on_the_benchmark_3_picnn():
    """The largest network (8 channels, 3 conv layers, 50 nodes): layer-by-layer blocks = torch.func over all of y."""
    from surrogate_nmpc.embeddings.efe import HorizonEquations
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = registry.get("plant", "b3").cls()
    sur = registry.get("surrogate", "picnn").cls()
    sur.bind(plant)
    d = registry.get("embedding", "efe").cls().derivatives(plant, sur)
    structured, dense = HorizonEquations(d, 2, 1), HorizonEquations(d, 2, 1, dense=True)
    rng = np.random.default_rng(1)
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    for _ in range(2):
        y = np.concatenate([rng.uniform(lo, hi, (3, *plant.state_shape)).ravel(), rng.uniform(u_lo, u_hi)])
        lam = rng.normal(size=structured.n_equations)
        np.testing.assert_allclose(structured.jacobian(y), dense.jacobian(y), rtol=0, atol=1e-10)
        np.testing.assert_allclose(structured.hessian(y, lam), dense.hessian(y, lam), rtol=0, atol=1e-10)


def test_the_efe_cache_never_returns_another_points_values():
    """One forward pass per point is cached under the bytes of y (the Hessian also under the multipliers'):
    moving the point, moving it back, changing only the multipliers, and overwriting y in place (CasADi
    reuses its buffers) each give what a fresh evaluation gives; on the explicitly named cpu device."""
    from surrogate_nmpc.embeddings.efe import EFEConfig, EFEEmbedding, HorizonEquations
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = registry.get("plant", "b1").cls()
    sur = registry.get("surrogate", "pinn").cls()
    sur.bind(plant)
    d = EFEEmbedding(EFEConfig(device="cpu")).derivatives(plant, sur)
    assert d.device.type == "cpu"
    cached = HorizonEquations(d, 3, 2)
    rng = np.random.default_rng(2)
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    y0, y1 = (
        np.concatenate(
            [rng.uniform(lo, hi, (4, *plant.state_shape)).ravel(), rng.uniform(u_lo, u_hi, (2, 2)).ravel()]
        )
        for _ in range(2)
    )
    lam0, lam1 = rng.normal(size=(2, cached.n_equations))
    buffer = y0.copy()
    sequence = [(y0, lam0), (y1, lam0), (y0, lam0), (y0, lam1), (buffer, lam1)]
    for k, (y, lam) in enumerate(sequence):
        if k == 4:
            buffer[:] = y1  # the same array, now holding another point
        fresh = HorizonEquations(d, 3, 2)
        got = cached.residuals(y), cached.jacobian(y), cached.hessian(y, lam), cached.residuals(y)
        want = fresh.residuals(y), fresh.jacobian(y), fresh.hessian(y, lam), fresh.residuals(y)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
    # the points differ enough for a stale entry to show
    assert np.abs(cached.residuals(y0) - cached.residuals(y1)).max() > 1e-3
    assert np.abs(cached.hessian(y0, lam0) - cached.hessian(y0, lam1)).max() > 1e-3
    with pytest.raises(ValueError, match="read-only"):
        cached.jacobian(y0)[0] = 0.0


@pytest.mark.skipif("__import__('torch').cuda.is_available()", reason="this machine has CUDA")
def test_efe_on_cuda_without_cuda_is_refused_in_one_line():
    with pytest.raises(ConfigError, match="device 'cuda': this torch build has no CUDA device available"):
        loop_for("b1", "pinn", "efe", "casadi-ipopt", device="cuda")


# ---- compatibility ----------------------------------------------------------------------------
def test_efe_needs_external_functions_and_a_surrogate():
    with pytest.raises(IncompatibleCombinationError, match="efe' needs external-functions"):
        loop_for("b1", "pinn", "efe", "pyomo-nl")
    with pytest.raises(IncompatibleCombinationError, match="needs surrogate"):
        build({"plant": "b1", "embedding": "efe"})


# ---- closed loops -----------------------------------------------------------------------------
#: (surrogate, embedding, backend) per plant; each must reproduce the first row's closed loop
COMBINATIONS = {
    "pinn": [
        ("efe", "pyomo-cyipopt"),
        ("efe", "casadi-ipopt"),
        ("ece-rs", "pyomo-cyipopt"),
        ("ece-fs", "pyomo-cyipopt"),
        ("ece-rs", "casadi-ipopt"),
        ("ece-fs", "casadi-ipopt"),
    ],
    "picnn": [
        ("efe", "pyomo-cyipopt"),
        ("efe", "casadi-ipopt"),
        ("ece-rs", "pyomo-cyipopt"),
        ("ece-fs", "pyomo-cyipopt"),
        ("ece-rs", "casadi-ipopt"),
        ("ece-fs", "casadi-ipopt"),
    ],
}
#: (embedding, backend) pairs that the registry allows under direct transcription but the closed loops above leave
#: out, and why; the meta-test below keeps COMBINATIONS and this complete (test_matrix.py solves each once)
LEFT_OUT = {
    (
        "efe",
        "pynumero",
    ): "Pyomo's own cyipopt interface, as pyomo-cyipopt, but needing the pynumero_ASL library",
    (
        "ece-fs",
        "pynumero",
    ): "Pyomo's own cyipopt interface, as pyomo-cyipopt, but needing the pynumero_ASL library",
    (
        "ece-rs",
        "pynumero",
    ): "Pyomo's own cyipopt interface, as pyomo-cyipopt, but needing the pynumero_ASL library",
    **{
        (embedding, "pyomo-casadi"): "pyomo-cyipopt's compilation in another Ipopt; test_pyomo_casadi.py "
        "compares its b1-pinn closed loop with pyomo-cyipopt's to 1e-6"
        for embedding in ("efe", "ece-fs", "ece-rs")
    },
    **{
        (embedding, "casadi-rti"): "one real-time iterate a step, not the optimum these loops compare; "
        "test_rti.py bounds efe's closed-loop cost on it"
        for embedding in ("efe", "ece-fs", "ece-rs")
    },
    ("ece-fs", "casadi-fatrop"): "a dense stage block of ~500 controls per step: 30 s per solve of b1-pinn "
    "at P = 40 on 2 cores; test_fatrop.py compares its closed loop with casadi-ipopt's at P = 4",
    **{
        (embedding, "casadi-fatrop"): "casadi-ipopt's problem stage by stage: test_fatrop.py compares its "
        "b1-pinn closed loops with casadi-ipopt's to 1e-6 (these loops took 1.5 min more with it)"
        for embedding in ("efe", "ece-rs")
    },
    (
        "ece-fs",
        "pyomo-nl",
    ): "ripopt through nl files: 2.5 s per solve of b1-picnn at P = 4, minutes for these closed loops",
    (
        "ece-rs",
        "pyomo-nl",
    ): "ripopt ran out of memory on the reduced space's nested expressions (test_matrix.SLOW)",
}
#: NLP sizes (variables, constraints) of each embedding and backend on Benchmark 1 with the shipped architectures
#: (on casadi-ipopt ECE has no input or output variables: ece-rs none of its own, ece-fs a ẑ and z per neuron)
SIZES = {
    ("pinn", "efe", "pyomo-cyipopt"): (430, 410),
    ("pinn", "efe", "casadi-ipopt"): (430, 410),
    ("pinn", "ece-rs", "pyomo-cyipopt"): (2190, 2170),
    ("pinn", "ece-fs", "pyomo-cyipopt"): (14990, 14970),
    ("pinn", "ece-rs", "casadi-ipopt"): (430, 410),
    ("pinn", "ece-fs", "casadi-ipopt"): (11950, 11930),
    ("picnn", "efe", "pyomo-cyipopt"): (430, 410),
    ("picnn", "efe", "casadi-ipopt"): (430, 410),
}


def _closed_loop(plant, surrogate, embedding, backend, steps, out, plant_options):
    loop = build(
        {
            "plant": {"name": plant, "options": plant_options},
            "surrogate": surrogate,
            "embedding": embedding,
            "backend": {"name": backend, "options": {"tol": 1e-10}},
            "steps": steps,
        }
    )
    summary = loop.run(out)
    return summary, read_jsonl(out / "steps.jsonl")


@pytest.mark.slow
@pytest.mark.parametrize(
    "plant, surrogate, steps, plant_options",
    [
        ("b1", "pinn", 6, {}),
        ("b1", "picnn", 6, {"prediction_horizon": 10}),
        ("b2", "picnn", 6, {"prediction_horizon": 10}),
    ],
)
def test_embeddings_give_the_same_closed_loop(plant, surrogate, steps, plant_options, tmp_path):
    """The paper's Fig. 10-11 finding: the embedding does not change the trajectory. The PICNN cases use a
    10-step horizon: their OMLT full-space builds take minutes at P = 40 on a 2-core machine."""
    from surrogate_nmpc.plugins import load_registry

    p = load_registry().get("plant", plant).cls()
    u_lo, u_hi = p.input_bounds()
    reference = None
    for embedding, backend in COMBINATIONS[surrogate]:
        summary, records = _closed_loop(
            plant, surrogate, embedding, backend, steps, tmp_path / f"{embedding}-{backend}", plant_options
        )
        assert summary["n_failed"] == 0, (embedding, backend)
        if (surrogate, embedding, backend) in SIZES and plant == "b1" and not plant_options:
            assert (summary["n_variables"], summary["n_constraints"]) == SIZES[surrogate, embedding, backend]
        u = steps_array(records, "u")
        if reference is None:
            reference = u
            continue
        assert np.abs(u - reference).max() / (u_hi - u_lo).min() < 1e-5, (embedding, backend)


def test_every_surrogate_embedding_and_backend_is_compared_or_left_out_with_a_reason(registry):
    """Each surrogate's closed loops cover every (embedding, backend) pair of the registry, bar those in LEFT_OUT."""
    from surrogate_nmpc.assembly import compatible_combinations

    for surrogate, rows in COMBINATIONS.items():
        pairs = {
            (e, b)
            for _, s, e, b, t in compatible_combinations(registry, "b1")
            if s == surrogate and t == "direct"
        }
        assert len(set(rows)) == len(rows) and not set(rows) & set(LEFT_OUT)
        assert set(rows) | set(LEFT_OUT) == pairs, surrogate
    assert all(LEFT_OUT.values())


@pytest.mark.parametrize("surrogate", ["pinn", "picnn"])
@pytest.mark.parametrize("embedding", ["efe", "ece-rs", "ece-fs"])
def test_nlp_sizes(surrogate, embedding):
    """x_0..x_P and the M moves, plus per step: nothing (efe); OMLT's inputs, scaled inputs, scaled
    outputs and outputs (ece-rs); and also the input layer and every pre- and post-activation (ece-fs).
    Every step's block is square, so the constraints are the variables less the free moves."""
    backend = "casadi-ipopt" if embedding == "efe" else "pyomo-cyipopt"
    options = {} if embedding == "efe" else {"check_formulation": False}
    loop = loop_for("b1", surrogate, embedding, backend, **options)
    P, M, n_x, n_u = 4, 2, 10, 2
    widths = [
        layer.weight.shape[0] for layer in loop.experiment.surrogate.description().dense_equivalent().layers
    ]
    n_in, n_out = n_x + n_u, n_x
    per_step = {"efe": 0, "ece-rs": 2 * n_in + 2 * n_out, "ece-fs": 3 * n_in + 2 * sum(widths) + 2 * n_out}[
        embedding
    ]
    assert loop.problem.n_variables == (P + 1) * n_x + M * n_u + P * per_step
    assert loop.problem.n_constraints == loop.problem.n_variables - M * n_u


def test_compiling_the_efe_grey_box_evaluates_no_derivatives(monkeypatch):
    """The Pyomo backends take the grey box's equations and their declared patterns, so a build costs no
    Jacobian or Hessian evaluation (the dense Benchmark 3 reference spent 192 s of its build on one); the
    first solve then evaluates them."""
    from surrogate_nmpc.embeddings.efe import HorizonEquations

    calls = []
    for name in ("jacobian", "hessian"):
        original = getattr(HorizonEquations, name)
        monkeypatch.setattr(
            HorizonEquations, name, lambda self, *a, _f=original, _n=name: calls.append(_n) or _f(self, *a)
        )
    loop = loop_for("b1", "pinn", "efe", "pyomo-cyipopt", derivatives="dense")
    assert calls == []
    plant = loop.plant
    result, _ = loop.problem.solve(
        plant.initial_state(),
        plant.setpoint(0),
        plant.initial_input(),
        loop.problem.initial_guess(plant.initial_state(), plant.initial_input()),
    )
    assert result.status.name in ("OPTIMAL", "ACCEPTABLE") and {"jacobian", "hessian"} <= set(calls)
