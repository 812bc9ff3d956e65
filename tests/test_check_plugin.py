"""`surrogate_nmpc.testing` and its door `surrogate-nmpc check-plugin`: every built-in and the cstr-cascade
plugin pass, a deliberately broken plant fails with the line that says what is wrong."""

import subprocess
import sys
import types

import pytest
from conftest import fake_distribution
from test_cli import run_cli
from test_matrix import RUN_BY_CHECK_PLUGIN

from surrogate_nmpc import hookimpl
from surrogate_nmpc.cli import main
from surrogate_nmpc.embeddings.mechanistic import MechanisticEmbedding
from surrogate_nmpc.errors import ConfigError, UnknownPluginError
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
from surrogate_nmpc.plugins import load_registry
from surrogate_nmpc.surrogates.neural import PINNSurrogate
from surrogate_nmpc.testing import check_component, component_checks, parametrize_with_checks

REGISTRY = load_registry()
#: the checks that run a closed loop and name its combination first
CLOSED_LOOP_CHECKS = (
    "short mechanistic closed loop has no failed solve",
    "closed loop agrees with the mechanistic reference",
)
#: every built-in component and the plugin example; the onnx surrogate needs a user's file, and
#: test_imported_networks.py checks it on one
CHECKED = [
    (kind, entry.name)
    for kind, entry in REGISTRY.entries()
    if entry.origin == "builtin" and (kind, entry.name) != ("surrogate", "onnx")
] + [("plant", "cstr-cascade")]
#: the ece embeddings are checked with the pinn: the first available network, the picnn, takes 5-12 s to build at P = 10
OPTIONS = {("embedding", "ece-fs"): ["--surrogate", "pinn"], ("embedding", "ece-rs"): ["--surrogate", "pinn"]}

BROKEN_PLANTS = '''
from surrogate_nmpc import hookimpl
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant


class NumpyOnly(IsothermalPFRPlant):
    """Benchmark 1 whose physics gains a term on every array type but numpy's: the NLP and the training loss
    would use another model than the simulator."""

    NAME = "b1-numpy-only"

    def rhs(self, x, u, ops):
        return super().rhs(x, u, ops) + (0.0 if ops.name == "numpy" else 1e-3)


class StartsOutside(IsothermalPFRPlant):
    """Benchmark 1 whose initial state lies above the concentration bound at the outlet."""

    NAME = "b1-starts-outside"

    def initial_state(self):
        x = super().initial_state()
        x[0, -1] = self.config.c_bounds[1] + 0.01
        return x


@hookimpl
def surrogate_nmpc_register_plants():
    return [NumpyOnly, StartsOutside]
'''


@pytest.mark.parametrize("kind, name", CHECKED, ids=[f"{kind}-{name}" for kind, name in CHECKED])
def test_check_plugin_passes_on_every_builtin_and_the_plugin_example(kind, name, capsys):
    """One line per check, none failed; a check that cannot run here (pynumero without its library, a
    network without a model for a plant) is a SKIP with its reason."""
    assert main(["check-plugin", name, "--kind", kind, *OPTIONS.get((kind, name), [])]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(component_checks(kind, name, REGISTRY))
    assert all(line.startswith(("PASS ", "SKIP ")) for line in lines), lines
    assert all(": " in line for line in lines if line.startswith("SKIP "))
    for combination in [c for c, component in RUN_BY_CHECK_PLUGIN.items() if component == (kind, name)]:
        assert any(
            f"PASS {check}: {combination}" in line for line in lines for check in CLOSED_LOOP_CHECKS
        ), (combination, lines)


@pytest.fixture(scope="module")
def broken_registry():
    module = types.ModuleType("broken_plants")
    exec(BROKEN_PLANTS, module.__dict__)
    return load_registry(extra_plugins=[module], autoload=False)


def test_a_plant_whose_physics_differs_off_numpy_fails_those_checks_only(broken_registry):
    results = {r.name: r for r in check_component("plant", "b1-numpy-only", broken_registry)}
    failed = {name for name, r in results.items() if r.passed is False}
    # the transcriptions refuse it too: the guard compares what each one constrains with the numpy residual
    assert failed == {f"physics agrees on {library} arrays" for library in ("torch", "casadi", "pyomo")} | {
        "direct-dae's step equations agree with step_residual",
        "short mechanistic closed loop has no failed solve",
    }
    assert results["short mechanistic closed loop has no failed solve"].detail.startswith(
        "PhysicsMismatchError: the mechanistic step equations on casadi arrays disagree with the step_residual "
        "of plant 'b1-numpy-only': field 'C' at node"
    )
    assert "the casadi residual differs from numpy's by" in results["physics agrees on casadi arrays"].detail
    assert all(r.passed for name, r in results.items() if name not in failed)


def test_a_plant_that_starts_outside_its_bounds_fails_with_the_entry_named(broken_registry):
    results = {r.name: r for r in check_component("plant", "b1-starts-outside", broken_registry)}
    line = results["initial state and input lie inside the bounds"].line
    assert (
        line
        == "FAIL initial state and input lie inside the bounds: initial state: C at node 9 = 1.01 is above its upper bound 1"
    )


def test_check_plugin_on_an_installed_broken_plant_prints_the_failing_line_and_exits_1(tmp_path):
    fake_distribution(tmp_path, "broken-plants", "broken_plants", BROKEN_PLANTS)
    proc = run_cli("check-plugin", "b1-numpy-only", pythonpath=tmp_path)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stdout.splitlines()
    assert "PASS initial state and input lie inside the bounds" in lines
    (casadi,) = [line for line in lines if line.startswith("FAIL physics agrees on casadi")]
    assert casadi.startswith(
        "FAIL physics agrees on casadi arrays: at 4 random states the casadi residual differs from numpy's by"
    )


def test_check_plugin_names_the_kinds_of_an_ambiguous_name_and_refuses_an_unknown_one(monkeypatch, capsys):
    class Direct(IsothermalPFRPlant):
        NAME = "direct"

    plugin = types.ModuleType("plant_named_direct")
    plugin.surrogate_nmpc_register_plants = hookimpl(lambda: [Direct])
    registry = load_registry(extra_plugins=[plugin], autoload=False)
    monkeypatch.setattr("surrogate_nmpc.plugins.load_registry", lambda: registry)
    assert main(["check-plugin", "direct"]) == 2
    err = capsys.readouterr().err
    assert err == (
        "surrogate-nmpc: error: 'direct' is the name of components of several kinds (plant, transcriber): "
        "choose one with --kind\n"
    )
    assert main(["check-plugin", "nowhere"]) == 2
    assert capsys.readouterr().err.startswith("surrogate-nmpc: error: no component is named 'nowhere'")
    assert main(["check-plugin", "nowhere", "--kind", "backend"]) == 2
    assert capsys.readouterr().err.startswith(
        "surrogate-nmpc: error: unknown backend 'nowhere'; known backends: casadi-fatrop, casadi-ipopt"
    )


def test_an_embedding_with_another_step_model_fails_the_agreement_with_the_numbers(tmp_path):
    class Drifting(MechanisticEmbedding):
        """The mechanistic step with a source term the plant does not have."""

        NAME = "mechanistic-drifting"

        def add_step_model(self, builder, plant, surrogate, x_next, x, u):
            ops = builder.ops
            builder.add_step_equalities(
                "drifting",
                lambda xn, xk, uk: (plant.step_residual(xn, xk, uk, ops) - 0.5).ravel(),
                x_next,
                x,
                u,
            )

    plugin = types.ModuleType("drifting_embedding")
    plugin.surrogate_nmpc_register_embeddings = hookimpl(lambda: [Drifting])
    registry = load_registry(extra_plugins=[plugin], autoload=False)
    (result,) = check_component("embedding", "mechanistic-drifting", registry)
    assert result.line.startswith(
        "FAIL closed loop agrees with the mechanistic reference: b1-mechanistic-drifting-casadi-ipopt-direct "
        "against b1-mechanistic-casadi-ipopt-direct over 5 steps: inputs differ by 0.1"
    )
    (result,) = check_component("embedding", "mechanistic", registry, plant="b2")
    assert result.line.startswith(
        "PASS closed loop agrees with the mechanistic reference: b2-mechanistic-pyomo-cyipopt-direct against"
    )


def test_a_surrogate_that_binds_to_no_plant_fails_and_a_choice_that_does_not_apply_is_refused():
    class Untrained(PINNSurrogate):
        NAME = "pinn-untrained"

    plugin = types.ModuleType("untrained_surrogate")
    plugin.surrogate_nmpc_register_surrogates = hookimpl(lambda: [Untrained])
    registry = load_registry(extra_plugins=[plugin], autoload=False)
    results = check_component("surrogate", "pinn-untrained", registry, plant="b1")
    assert [r.line.split(":")[0] for r in results] == [
        "SKIP binds to b1",
        "SKIP predict on b1 is batched and unbatched consistent",
        "SKIP description reproduces predict on b1",
        "FAIL binds to at least one plant",
    ]
    assert results[0].detail.startswith("ModelFileError: no shipped pinn-untrained model for plant 'b1'")
    with pytest.raises(ConfigError, match="a plant is not checked on a surrogate: nothing can be chosen"):
        check_component("plant", "b1", registry, surrogate="pinn")
    with pytest.raises(UnknownPluginError, match="unknown plant 'b9'"):
        check_component("embedding", "efe", registry, plant="b9")


@parametrize_with_checks([("plant", "cstr-cascade")])
def test_the_plugin_example_as_its_author_would_test_it(check):
    check()


def test_the_checks_import_without_pytest():
    code = "import sys, surrogate_nmpc.testing; assert 'pytest' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_failed_check_fails_its_pytest_case_with_the_line(broken_registry):
    (check,) = [
        c
        for c in parametrize_with_checks([("plant", "b1-numpy-only")], broken_registry).args[1]
        if c.name == "physics agrees on pyomo arrays"
    ]
    with pytest.raises(AssertionError, match="FAIL physics agrees on pyomo arrays: at 4 random states"):
        check()
