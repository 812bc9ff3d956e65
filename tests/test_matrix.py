"""Every compatible combination the registry lists, third-party plugins included, assembles, builds and
solves once on a short horizon, or is refused the way the library means to refuse it.

Test ids are the names of a combination joined, the surrogate left out where none is used
(b1-pinn-efe-casadi-ipopt-direct). A combination with an unavailable part is skipped with that part's
reason, and those too slow for the suite are listed in SLOW with theirs; the meta-test proves that the
ids are the registry's combinations, each run, refused or skipped on purpose. A combination a component
refuses from the classes alone (direct-dae for a plant with its own accumulation) is not listed at all;
NOT_LISTED checks that, and that `build` still refuses it. Closed loops over whole runs
stay in the slow agreement tests of test_backends.py and test_embeddings.py.
"""

from fnmatch import fnmatch

import numpy as np
import pytest

from surrogate_nmpc import build
from surrogate_nmpc.assembly import compatible_combinations
from surrogate_nmpc.errors import ConfigError, ModelFileError, ProblemTooLargeError
from surrogate_nmpc.interfaces import KINDS
from surrogate_nmpc.plugins import load_registry
from surrogate_nmpc.surrogates.imported import OnnxSurrogate
from surrogate_nmpc.surrogates.neural import NeuralSurrogate, shipped_model
from surrogate_nmpc.testing import SHORT_HORIZON

REGISTRY = load_registry()
COMBINATIONS = list(compatible_combinations(REGISTRY))

#: combinations refused by design, by id pattern: the error and what its message says
REFUSED = {
    "b3-picnn-ece-rs-pyomo-*": (ProblemTooLargeError, "symbolic Hessian of about .* Use ece-fs"),
    # a shipped horizon model is made for its plant's default horizons, not the short one here
    # (test_horizon.py runs it in closed loop)
    "*-horizon-efe-*": (ModelFileError, "trained for prediction_horizon = 40, control_horizon = 10"),
}
#: combinations a component refuses from the classes alone (`Component.refusal`): not listed, and `build`
#: refuses them up front with this message
NOT_LISTED = {
    ("b3", None, "mechanistic", "pyomo-cyipopt", "direct-dae"): (
        ConfigError,
        "direct-dae' needs a plant whose time derivative acts on the state itself; 'b3'",
    ),
}
#: combinations not built here, by id pattern, and why
SLOW = {
    "*-ece-rs-pyomo-nl-direct": "ripopt reads the reduced-space network's nested expressions from the nl file: "
    "b1-pinn at P = 1 was killed near 10 GB resident, b1-picnn took 52 s per solve",
    "b3-picnn-ece-fs-pyomo-*": "Benchmark 3's full-space PICNN: 56 s to build and 63 s for one solve at P = 2 on pyomo-cyipopt "
    "(2 busy cores); docs/benchmarks.md has its bench run",
    "b3-picnn-ece-*-casadi-ipopt-direct": "Benchmark 3's PICNN as CasADi MX at P = 2 on 2 busy cores: ece-rs 22 s to build "
    "and 73 s for one solve, ece-fs 41 s and 321 s (CasADi's own loops over 250 directions of the banded conv "
    "matrices); the bench row b3-picnn-ece-rs-casadi-ipopt runs the reduced space",
    # what follows takes 6-13 s on 2 busy cores, together a minute more than the suite may grow;
    # each is run elsewhere, as said
    "b3-*-scipy-slsqp-shooting": "9-13 s for one solve: every objective evaluation rolls the 250 states out through "
    "backward-Euler solves with sensitivities (test_b3.py checks those against finite differences)",
    "b3-mechanistic-pyomo-*-direct": "7-8 s to compile the 250-state Pyomo model; test_b3.py runs pyomo-cyipopt's closed loop (slow)",
    # pyomo-casadi: pyomo-cyipopt's compilation solved by another Ipopt; each b1-pinn embedding and b1's
    # mechanistic model run in closed loop against pyomo-cyipopt there, and its other rows here would
    # repeat pyomo-cyipopt's
    "*-pyomo-casadi-direct": "test_pyomo_casadi.py runs b1's mechanistic and b1-pinn closed loops against "
    "pyomo-cyipopt; the other combinations compile as pyomo-cyipopt's, run here",
    "b1-pinn-ece-?s-pyomo-cyipopt-direct": "test_pyomo_casadi.py runs its closed loop (pyomo-casadi's reference)",
    "b3-picnn-efe-pyomo-cyipopt-direct": "6 s; b3-picnn-efe-casadi-ipopt-direct runs the same network here",
    "b2-*-ece-rs-pyomo-cyipopt-direct": "8-13 s for the reduced space's nested symbolic Hessian; test_embeddings.py runs "
    "b2-picnn's closed loop (slow) and b1-pinn's runs in test_pyomo_casadi.py",
    "b1-picnn-ece-fs-casadi-fatrop-direct": "20 s at P = 2: every neuron's two variables are controls of a dense "
    "stage block for fatrop; test_fatrop.py runs b1-pinn's full space against casadi-ipopt",
    "b2-*-ece-fs-casadi-fatrop-direct": "7-18 s at P = 2 (dense stage blocks of the neurons, as above)",
    "b3-*-casadi-fatrop-direct": "Benchmark 3's 253 states and their lifted next states are one dense stage block "
    "of about 500 x 500 for fatrop: minutes per solve; docs/benchmarks.md has the measured rows",
    "b3-*-casadi-rti-direct": "CasADi's Hessian of the objective and Jacobian over Benchmark 3's 75,000 variables "
    "and OSQP's first, cold solve: test_rti.py runs Benchmark 1's real-time iterations",
    "b3-mechanistic-casadi-ipopt-condensed": "6 s: the plant's own rollout with sensitivities, as "
    "b3's shooting; test_condensed.py runs the mechanistic condensed loop on b1",
    **{
        f"b3-{surrogate}-efe-casadi-ipopt-condensed": "2-3 s; b3-picnn-efe-casadi-ipopt-condensed runs the "
        "same transcription here"
        for surrogate in ("pinn", "onnx")
    },
    "b1-picnn-ece-*-pyomo-cyipopt-direct": "4 s to build; test_embeddings.py builds it at P = 4 (test_nlp_sizes) and runs "
    "its 20-step closed loop (slow)",
}
#: combinations that test_check_plugin.py runs in closed loop, on this horizon or a longer one, by the component
#: whose check runs them (a plant's mechanistic loop, the agreement check of an embedding); 1-4 s each
RUN_BY_CHECK_PLUGIN = {
    "b3-mechanistic-casadi-ipopt-direct": ("plant", "b3"),
    "b1-pinn-ece-fs-casadi-ipopt-direct": ("embedding", "ece-fs"),
    "b1-pinn-ece-rs-casadi-ipopt-direct": ("embedding", "ece-rs"),
}


def combination_id(combination) -> str:
    return "-".join(name for name in combination if name)


def expected_refusal(combination):
    """(error, message pattern) for a combination the library refuses, else None. A built-in network
    binds only to the plants it was trained for (a shipped model file)."""
    choice = dict(zip(KINDS, combination))
    surrogate = choice["surrogate"] and REGISTRY.get("surrogate", choice["surrogate"]).cls
    if (
        surrogate
        and issubclass(surrogate, NeuralSurrogate)
        and not shipped_model(choice["plant"], choice["surrogate"]).is_file()
    ):
        return ModelFileError, f"no shipped {choice['surrogate']} model for plant '{choice['plant']}'"
    if surrogate is OnnxSurrogate:  # a user's file; test_imported_networks.py runs it in every embedding
        return ModelFileError, "surrogate 'onnx' needs option `model`"
    return next(
        (refusal for pattern, refusal in REFUSED.items() if fnmatch(combination_id(combination), pattern)),
        None,
    )


def slow_reason(combination):
    return next(
        (reason for pattern, reason in SLOW.items() if fnmatch(combination_id(combination), pattern)), None
    )


@pytest.mark.parametrize("combination", COMBINATIONS, ids=[combination_id(c) for c in COMBINATIONS])
def test_combination_builds_and_solves_on_a_short_horizon(combination):
    choice = {kind: name for kind, name in zip(KINDS, combination) if name is not None}
    for kind, name in choice.items():
        availability = REGISTRY.get(kind, name).availability()
        if not availability:
            pytest.skip(f"{kind} {name}: {availability.reason}")
    config = {**choice, "plant": {"name": choice["plant"], "options": SHORT_HORIZON}}
    refusal = expected_refusal(combination)
    if refusal is not None:
        with pytest.raises(refusal[0], match=refusal[1]):
            build(config, REGISTRY)
        return
    if slow_reason(combination):
        pytest.skip(slow_reason(combination))
    if combination_id(combination) in RUN_BY_CHECK_PLUGIN:
        kind, name = RUN_BY_CHECK_PLUGIN[combination_id(combination)]
        pytest.skip(f"run in closed loop by test_check_plugin.py (check-plugin {name} --kind {kind})")
    loop = build(config, REGISTRY)
    plant, problem = loop.plant, loop.problem
    x0, u0 = plant.initial_state(), plant.initial_input()
    result, plan = problem.solve(x0, plant.setpoint(0), u0, problem.initial_guess(x0, u0))
    assert result.status.success, (result.status, result.message)
    u_lo, u_hi = plant.input_bounds()
    assert plan.u.shape == (SHORT_HORIZON["control_horizon"], plant.n_inputs)
    assert np.all(plan.u >= u_lo - 1e-8) and np.all(plan.u <= u_hi + 1e-8), plan.u


def test_the_matrix_covers_every_compatible_combination_the_registry_lists(registry):
    """The collected ids are the registry's combinations, one each, with the plugin's plant among them;
    every refusal and skip pattern still names a combination."""
    (mark,) = [
        m for m in test_combination_builds_and_solves_on_a_short_horizon.pytestmark if m.name == "parametrize"
    ]
    ids = mark.kwargs["ids"]
    assert len(set(ids)) == len(ids)
    assert set(ids) == {combination_id(c) for c in compatible_combinations(registry)}
    assert {"b1-pinn-efe-casadi-ipopt-direct", "cstr-cascade-mechanistic-casadi-ipopt-direct"} <= set(ids)
    for pattern in (*REFUSED, *SLOW, *RUN_BY_CHECK_PLUGIN):
        assert any(fnmatch(i, pattern) for i in ids), f"{pattern!r} names no combination"
    assert all(SLOW.values())


@pytest.mark.parametrize("combination", list(NOT_LISTED), ids=[combination_id(c) for c in NOT_LISTED])
def test_a_combination_refused_by_a_component_is_not_listed_and_not_built(combination):
    error, message = NOT_LISTED[combination]
    assert combination_id(combination) not in {combination_id(c) for c in COMBINATIONS}
    assert not any(fnmatch(combination_id(c), "b3-*-direct-dae") for c in COMBINATIONS)
    choice = {kind: name for kind, name in zip(KINDS, combination) if name is not None}
    with pytest.raises(error, match=message):
        build({**choice, "plant": {"name": choice["plant"], "options": SHORT_HORIZON}}, REGISTRY)
