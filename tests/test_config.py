"""Configuration errors name the field, the bad value and what is allowed; the CLI prints them in one line."""

import subprocess
import sys
import types

import pytest

from surrogate_nmpc import hookimpl
from surrogate_nmpc.assembly import assemble, compatible_combinations
from surrogate_nmpc.backends.casadi_ipopt import CasadiIpoptBackend
from surrogate_nmpc.config import experiment_config, load_config_file
from surrogate_nmpc.embeddings.mechanistic import MechanisticEmbedding
from surrogate_nmpc.errors import ConfigError, IncompatibleCombinationError, UnknownPluginError
from surrogate_nmpc.plugins import load_registry


def test_wrong_type_names_field_and_value(registry):
    config = experiment_config({"plant": {"name": "b1", "options": {"dt": "fast"}}})
    with pytest.raises(ConfigError) as err:
        assemble(config, registry)
    assert "plant.options.dt" in str(err.value) and "'fast'" in str(err.value)


def test_unknown_option_lists_allowed_ones(registry):
    config = experiment_config(
        {"plant": "b1", "backend": {"name": "casadi-ipopt", "options": {"tolerance": 1e-6}}}
    )
    with pytest.raises(ConfigError) as err:
        assemble(config, registry)
    message = str(err.value)
    assert (
        "backend.options.tolerance: unknown option" in message and "tol" in message and "max_iter" in message
    )


def test_unknown_top_level_key():
    with pytest.raises(ConfigError, match="horizon: unknown option"):
        experiment_config({"plant": "b1", "horizon": 3})


def test_unknown_plugin_lists_known_ones(registry):
    with pytest.raises(UnknownPluginError) as err:
        assemble(experiment_config({"plant": "b1", "backend": "gurobi"}), registry)
    assert "unknown backend 'gurobi'" in str(err.value) and "casadi-ipopt" in str(err.value)


class PyomoOnlyEmbedding(MechanisticEmbedding):
    NAME = "pyomo-only"
    REQUIRES = frozenset({"algebraic-nlp", "pyomo"})


class FakePyomoBackend(CasadiIpoptBackend):
    NAME = "fake-pyomo"
    PROVIDES = frozenset({"algebraic-nlp", "pyomo"})


@pytest.fixture
def extended_registry():
    plugin = types.ModuleType("extra")
    plugin.surrogate_nmpc_register_embeddings = hookimpl(lambda: [PyomoOnlyEmbedding])
    plugin.surrogate_nmpc_register_backends = hookimpl(lambda: [FakePyomoBackend])
    return load_registry(extra_plugins=[plugin], autoload=False)


def test_incompatible_combination_is_refused_with_the_compatible_choices(extended_registry):
    config = experiment_config({"plant": "b1", "embedding": "pyomo-only", "backend": "casadi-ipopt"})
    with pytest.raises(IncompatibleCombinationError) as err:
        assemble(config, extended_registry)
    message = str(err.value)
    assert "embedding 'pyomo-only' needs pyomo" in message
    assert "backend: fake-pyomo" in message and "embedding: mechanistic" in message


def test_compatible_combinations_enumerates_only_valid_ones(extended_registry):
    combos = set(compatible_combinations(extended_registry, "b1"))
    assert ("b1", None, "pyomo-only", "fake-pyomo", "direct") in combos
    assert ("b1", None, "pyomo-only", "casadi-ipopt", "direct") not in combos
    assert ("b1", None, "mechanistic", "casadi-ipopt", "direct") in combos


def test_toml_maps_onto_the_models(tmp_path, registry):
    path = tmp_path / "exp.toml"
    path.write_text(
        'steps = 3\nembedding = "mechanistic"\n[plant]\nname = "b1"\n[plant.options]\ncontrol_horizon = 5\n'
        '[backend]\nname = "casadi-ipopt"\noptions = { tol = 1e-7 }\n'
    )
    experiment = assemble(experiment_config(load_config_file(path)), registry)
    assert experiment.plant.config.control_horizon == 5
    assert experiment.backend.config.tol == 1e-7
    assert experiment.resolved["steps"] == 3
    assert experiment.resolved["plant"]["options"]["prediction_horizon"] == 40  # defaults are resolved


def test_bad_toml_is_a_config_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("plant = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_file(path)


@pytest.mark.parametrize(
    "argv, expected",
    [
        (
            ["run", "b1", "--embedding", "nope"],
            "unknown embedding 'nope'; known embeddings: ece-fs, ece-rs, efe, mechanistic",
        ),
        (["run", "b9"], "unknown plant 'b9'; known plants: b1, b2"),
        (["run", "b1", "--steps", "-1"], "steps: Input should be greater than 0 (got -1)"),
        (["run", "b1", "--config", "/nonexistent.toml"], "config file '/nonexistent.toml' does not exist"),
        (["run"], "name a plant"),
    ],
)
def test_cli_prints_one_line_errors_without_traceback(argv, expected):
    proc = subprocess.run([sys.executable, "-m", "surrogate_nmpc.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith("surrogate-nmpc: error: ") and expected in lines[0]


@pytest.mark.parametrize(
    "plant, options, message",
    [
        ("b1", {"c_bounds": [0.1, float("inf")]}, "plant.options.c_bounds.1: Input should be a finite number (got inf)"),
        ("b1", {"flow_bounds": [float("nan"), 1.0]}, "plant.options.flow_bounds.0: Input should be a finite number (got nan)"),
        ("b1", {"c_initial": float("nan")}, "plant.options.c_initial: Input should be a finite number (got nan)"),
        ("b2", {"u_initial": [1.0, 2.2, float("-inf"), 305.0]}, "plant.options.u_initial.2: Input should be a finite number (got -inf)"),
        ("b1", {"c_out_setpoint": float("inf")}, "plant.options.c_out_setpoint: Input should be a finite number (got inf)"),
        (
            "b1",
            {"setpoint_changes": [[-5, 0.3]]},
            "setpoint_changes: the change to 0.3 at step -5 is at a negative step; steps count from 0",
        ),
        (
            "b1",
            {"c_out_setpoint": 1.5},
            "plant.options.c_out_setpoint: the setpoint from step 0 on, C_out = 1.5 is outside its bounds [0.1, 1]",
        ),
        (
            "b1",
            {"setpoint_changes": [[50, 0.05]]},
            "plant.options.setpoint_changes: the setpoint from step 50 on, C_out = 0.05 is outside its bounds [0.1, 1]",
        ),
        (
            "b2",
            {"t_out_setpoint_changes": [[50, 330.0]]},
            "plant.options.t_out_setpoint_changes: the setpoint from step 50 on, T_out = 330 is outside its bounds [300, 320]",
        ),
    ],
)  # fmt: skip
def test_non_finite_values_negative_change_steps_and_unreachable_setpoints_are_refused_at_config(
    registry, plant, options, message
):
    config = experiment_config({"plant": {"name": plant, "options": options}})
    with pytest.raises(ConfigError) as err:
        assemble(config, registry)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_setpoint_change_after_the_last_step_is_not_refused(registry):
    config = experiment_config(
        {"plant": {"name": "b1", "options": {"setpoint_changes": [[50, 2.0]]}}, "steps": 10}
    )
    assert assemble(config, registry).plant.setpoint(60).tolist() == [2.0]  # never reached in 10 steps


@pytest.mark.parametrize("value", ["yes", "true", 1, "no"])
def test_fail_on_solve_error_takes_only_true_or_false(value):
    with pytest.raises(
        ConfigError, match=f"fail_on_solve_error: Input should be a valid boolean \\(got {value!r}\\)"
    ):
        experiment_config({"plant": "b1", "fail_on_solve_error": value})
    assert experiment_config({"plant": "b1", "fail_on_solve_error": True}).fail_on_solve_error is True
