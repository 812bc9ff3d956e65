"""pyomo-casadi (the compiled Pyomo model solved by the casadi wheel's Ipopt) gives pyomo-cyipopt's closed
loops, takes PyNumero grey boxes through CasADi callbacks, and needs neither cyipopt nor the ASL."""

import importlib.util

import pytest
from conftest import needs, read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.errors import ConfigError
from surrogate_nmpc.testing import closed_loop_differences

pytestmark = needs("pyomo", "casadi", "cyipopt")

#: a short horizon keeps the builds quick; a light move penalty lets the inputs move within it
SHORT = {"prediction_horizon": 4, "control_horizon": 2, "weight_flow": 0.01}


def _closed_loop(registry, surrogate, embedding, backend, out):
    config = {
        "plant": {"name": "b1", "options": SHORT},
        "embedding": embedding,
        "backend": {"name": backend, "options": {"tol": 1e-10}},
        "steps": 2,
    }
    if surrogate:
        config["surrogate"] = surrogate
    summary = build(config, registry).run(out)
    return summary, read_jsonl(out / "steps.jsonl")


@pytest.mark.parametrize(
    "surrogate, embedding",
    [
        (None, "mechanistic"),
        pytest.param("pinn", "efe", marks=needs("torch", "safetensors")),
        pytest.param("pinn", "ece-rs", marks=needs("torch", "safetensors", "omlt")),
        pytest.param("pinn", "ece-fs", marks=needs("torch", "safetensors", "omlt")),
    ],
)
def test_pyomo_casadi_gives_the_pyomo_cyipopt_closed_loop(registry, surrogate, embedding, tmp_path):
    """Same compilation, same Ipopt options, another Ipopt build: the same closed loop to 1e-6 of the ranges."""
    summary, steps = _closed_loop(registry, surrogate, embedding, "pyomo-casadi", tmp_path / "casadi")
    ref_summary, reference = _closed_loop(
        registry, surrogate, embedding, "pyomo-cyipopt", tmp_path / "cyipopt"
    )
    assert summary["n_failed"] == 0 and ref_summary["n_failed"] == 0
    assert (summary["n_variables"], summary["n_constraints"]) == (
        ref_summary["n_variables"],
        ref_summary["n_constraints"],
    )
    plant = registry.get("plant", "b1").cls()
    moved, _ = closed_loop_differences(
        plant, reference, [{**s, "u": plant.initial_input()} for s in reference]
    )
    assert moved > 1e-3  # the controller moved the inputs: the comparison is not of two resting loops
    du, dy = closed_loop_differences(plant, steps, reference)
    assert du < 1e-6 and dy < 1e-6, (du, dy)
    info = summary["solver"]
    assert "casadi nlpsol" in info["solver"] and {"casadi_version", "ipopt_version"} <= set(info)
    assert info["ipopt_options"]["tol"] == 1e-10 and info["exact_hessian"] is True


def test_pyomo_casadi_needs_only_pyomo_and_casadi(monkeypatch, registry):
    real = importlib.util.find_spec
    for missing in ("cyipopt", "casadi"):
        monkeypatch.setattr(
            importlib.util, "find_spec", lambda name, *a, _m=missing: None if name == _m else real(name, *a)
        )
        availability = registry.get("backend", "pyomo-casadi").availability()
        if missing == "cyipopt":
            assert availability.ok
        else:
            assert not availability and availability.reason == "needs casadi: pip install pyomo casadi"


def test_pyomo_casadi_refuses_options_its_ipopt_does_not_take(registry):
    with pytest.raises(
        ConfigError, match="backend 'pyomo-casadi': Ipopt refused the options: "
    ):  # a name passed through (backends/option_passthrough.py) with a value Ipopt does not take
        build(
            {
                "plant": "b1",
                "backend": {"name": "pyomo-casadi", "options": {"options": {"mu_strategy": "sideways"}}},
            },
            registry,
        )
