"""The NLP's size is estimated before anything is built (`sizes`) and a build that cannot fit in memory
is refused in one line; silly option values are capped in the configs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import needs

from surrogate_nmpc import sizes
from surrogate_nmpc.assembly import assemble, compatible_combinations
from surrogate_nmpc.config import experiment_config
from surrogate_nmpc.errors import ConfigError, ProblemTooLargeError, UnavailablePluginError


def test_a_silly_horizon_is_refused_in_one_line_at_once(tmp_path, capsys):
    from surrogate_nmpc.cli import main

    status = main(
        ["run", "b1", "--set", "plant.options.prediction_horizon=100000000", "--out", str(tmp_path / "r")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1
    assert "prediction_horizon = 100000000 is above its cap of 10,000" in err[0]


@pytest.mark.parametrize(
    "option, value", [("control_horizon", 10**7), ("n_steps", 10**9), ("n_nodes", 10**6)]
)
def test_other_sizes_are_capped_in_the_plant_config(option, value):
    from surrogate_nmpc.config import validate_options
    from surrogate_nmpc.plants.pfr import IsothermalPFRPlant

    with pytest.raises(ConfigError, match=f"{option} = {value} is above its cap"):
        validate_options(
            IsothermalPFRPlant.Config, {option: value, "prediction_horizon": 10**4}, "plant.options"
        )


def test_a_build_that_cannot_fit_is_refused_before_anything_is_built(registry, monkeypatch, tmp_path):
    """A horizon under the cap, on a machine with 1 GiB available: refused with the numbers, and the
    transcriber never starts (nothing is allocated)."""
    import surrogate_nmpc
    from surrogate_nmpc.controller import build_into
    from surrogate_nmpc.transcribers.direct import DirectTranscriber

    monkeypatch.setattr(sizes, "available_memory_bytes", lambda: 2.0**30)
    monkeypatch.setattr(DirectTranscriber, "build", lambda *a, **k: pytest.fail("the build started"))
    config = {"plant": {"name": "b1", "options": {"prediction_horizon": 10_000}}, "backend": "casadi-ipopt"}
    with pytest.raises(ProblemTooLargeError) as refused:
        surrogate_nmpc.build(config, registry)
    message = str(refused.value)
    assert len(message.splitlines()) == 1
    # (P + 1) 10 states and M = 10 moves of 2 inputs; 10 initial-state rows and P 10 step rows
    assert "100,030 variables, 100,010 constraints" in message
    assert "more than the 1.0 GiB available" in message and "prediction_horizon (now 10000)" in message
    with pytest.raises(ProblemTooLargeError):  # built into a run folder, the run's record says why
        build_into(assemble(experiment_config(config), registry), tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] == "failed" and summary["failure"] == message and summary["n_steps"] == 0


def test_every_built_in_combination_has_an_estimate(registry):
    checked = 0
    for plant, surrogate, embedding, backend, transcriber in compatible_combinations(registry, "b1"):
        if surrogate not in (None, "pinn", "picnn"):
            continue  # onnx needs a user's file
        config = {"plant": plant, "embedding": embedding, "backend": backend, "transcriber": transcriber}
        if surrogate:
            config["surrogate"] = surrogate
        try:
            experiment = assemble(experiment_config(config), registry)
        except UnavailablePluginError:  # pynumero without its ASL library, here
            continue
        checked += 1
        size = sizes.experiment_estimate(experiment)
        assert size is not None and size.variables > 0 and size.bytes > 0, (embedding, transcriber)
    assert checked >= 20


def built_counts(experiment):
    """(variables, constraints, Jacobian nonzeros, lower-triangle Hessian nonzeros) of the built NLP
    of a casadi-ipopt experiment, from CasADi's own sparsity patterns."""
    import casadi as ca

    from surrogate_nmpc.controller import _build_problem

    problem, _ = _build_problem(experiment)
    nlp = problem.nlp._nlp
    x, g = nlp["x"], nlp["g"]
    lam = type(x).sym("lam", g.numel())
    hessian = ca.tril(ca.hessian(nlp["f"] + ca.dot(lam, g), x)[0])
    return (
        problem.n_variables,
        problem.n_constraints,
        ca.jacobian(g, x).sparsity().nnz(),
        hessian.sparsity().nnz(),
    )


@needs("casadi", "torch")
@pytest.mark.parametrize("embedding, surrogate", [("mechanistic", None), ("efe", "pinn"), ("ece-fs", "pinn")])
def test_the_estimate_bounds_a_real_b1_build_within_a_factor(registry, embedding, surrogate):
    config = {
        "plant": {"name": "b1", "options": {"prediction_horizon": 6, "control_horizon": 3}},
        "embedding": embedding,
        "backend": "casadi-ipopt",
    }
    if surrogate:
        config["surrogate"] = surrogate
    if embedding == "efe":
        config["embedding"] = {"name": "efe", "options": {"evaluator": "casadi"}}  # differentiable by CasADi
    experiment = assemble(experiment_config(config), registry)
    size = sizes.experiment_estimate(experiment)
    estimated = np.array([size.variables, size.constraints, size.jacobian_nonzeros, size.hessian_nonzeros])
    built = np.array(built_counts(experiment))
    if embedding in ("mechanistic", "efe"):  # the states, the moves and one row per state: exact
        assert size.variables == built[0] == 7 * 10 + 3 * 2
        assert size.constraints == built[1] == 10 + 6 * 10
    assert np.all(estimated >= built), (estimated, built)  # an upper bound ...
    assert np.all(estimated <= 10 * built), (estimated, built)  # ... within a factor


def test_shooting_counts_the_moves_and_the_state_bounds(registry):
    experiment = assemble(
        experiment_config(
            {
                "plant": {"name": "b1", "options": {"prediction_horizon": 8, "control_horizon": 2}},
                "backend": "scipy-slsqp",
                "transcriber": "shooting",
            }
        ),
        registry,
    )
    size = sizes.experiment_estimate(experiment)
    problem = experiment.transcriber.build(experiment.plant, experiment.embedding, experiment.backend)
    assert size.variables == problem.n_variables == 4
    assert size.constraints >= problem.n_constraints


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_the_memory_limit_is_the_control_groups(tmp_path, monkeypatch, version):
    """In a container or batch job the limit is the group's (cgroup v2 memory.max, v1 limit_in_bytes),
    where it is below the physical memory, and what is left is that limit less the group's usage (what
    the size checks and ECE-RS's Hessian guard count)."""
    from surrogate_nmpc import memory

    if version == "v2":
        (tmp_path / "memory.max").write_text("1073741824\n")
        (tmp_path / "memory.current").write_text("268435456\n")
    else:
        (tmp_path / "memory").mkdir()
        (tmp_path / "memory" / "memory.limit_in_bytes").write_text("1073741824\n")
        (tmp_path / "memory" / "memory.usage_in_bytes").write_text("268435456\n")
    real = memory.cgroup_memory
    monkeypatch.setattr(memory, "cgroup_memory", lambda root=None: real(str(tmp_path)))
    monkeypatch.setattr(memory, "physical_memory_bytes", lambda: 64.0 * 2**30)
    assert memory.memory_limit_bytes() == 2**30
    assert memory.cgroup_memory_left() == 3 * 2**28
    monkeypatch.setattr(memory, "physical_memory_bytes", lambda: 2.0**29)
    assert memory.memory_limit_bytes() == 2**29
    (tmp_path / ("memory.max" if version == "v2" else "memory/memory.limit_in_bytes")).write_text(
        "max\n" if version == "v2" else f"{2**63 - 4096}\n"
    )  # no limit
    assert memory.cgroup_memory_left() is None and memory.memory_limit_bytes() == 2**29
