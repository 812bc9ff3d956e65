"""Each formulation's linear-solver defaults reach Ipopt, the summary says which ran, the user's options win."""

import json
import re

import numpy as np
import pytest

from surrogate_nmpc import build
from surrogate_nmpc.assembly import assemble
from surrogate_nmpc.config import experiment_config
from surrogate_nmpc.embeddings.mechanistic import MechanisticEmbedding
from surrogate_nmpc.errors import ConfigError

#: Benchmark 1 over a short horizon: the linear solver's choice, not the problem's size, is under test
B1 = {"name": "b1", "options": {"prediction_horizon": 4, "control_horizon": 2}}


def _banner_solver(loop, capfd) -> tuple[str, np.ndarray]:
    """The linear solver Ipopt's banner names for one solve from the initial guess, and the plan's inputs
    (casadi prints through Python's sys.stdout, which pytest holds: capfd sees both)."""
    x0, u0 = loop.plant.initial_state(), loop.plant.initial_input()
    capfd.readouterr()
    result, plan = loop.problem.solve(x0, loop.plant.setpoint(60), u0, loop.problem.initial_guess(x0, u0))
    assert result.status.success
    return re.search(r"running with linear solver (\w+)", capfd.readouterr().out).group(1).lower(), plan.u


def test_a_formulation_default_reaches_ipopt_and_a_user_linear_solver_overrides_it(
    registry, monkeypatch, tmp_path, capfd
):
    monkeypatch.setattr(MechanisticEmbedding, "SOLVER_HINTS", {"linear_solver": "spral"})
    monkeypatch.setenv("OMP_CANCELLATION", "TRUE")
    monkeypatch.setenv("OMP_PROC_BIND", "TRUE")
    loud = {"print_level": 5}
    defaulted = build(
        {"plant": B1, "backend": {"name": "casadi-ipopt", "options": loud}, "steps": 1}, registry
    )
    chosen = build(
        {
            "plant": B1,
            "backend": {"name": "casadi-ipopt", "options": {**loud, "linear_solver": "mumps"}},
            "steps": 1,
        },
        registry,
    )
    (ran_default, u_default), (ran_chosen, u_chosen) = (
        _banner_solver(defaulted, capfd),
        _banner_solver(chosen, capfd),
    )
    assert (ran_default, ran_chosen) == ("spral", "mumps")
    # another factorization, the same optimum
    np.testing.assert_allclose(u_default, u_chosen, rtol=1e-6, atol=1e-8)
    # the bench's switch: the same build, solved with other options
    chosen.problem.nlp.set_ipopt_config(defaulted.experiment.backend.config)
    assert _banner_solver(chosen, capfd)[0] == "spral"
    chosen.problem.nlp.set_ipopt_config(chosen.experiment.backend.config)
    summary = chosen.run(tmp_path / "run")
    assert summary["solver"]["linear_solver"] == "mumps auto (MUMPS chooses)"
    assert (
        json.loads((tmp_path / "run" / "summary.json").read_text())["config"]["backend"]["options"][
            "linear_solver"
        ]
        == "mumps"
    )


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_the_summary_names_the_ordering_a_formulation_default_or_the_user_chose(
    registry, monkeypatch, backend
):
    if backend == "pyomo-cyipopt":
        pytest.importorskip("cyipopt")
    monkeypatch.setattr(MechanisticEmbedding, "SOLVER_HINTS", {"mumps_ordering": "amd"})
    infos = {
        ordering: build(
            {"plant": B1, "backend": {"name": backend, "options": options}, "steps": 1}, registry
        ).problem.solver_info()
        for ordering, options in (("default", {}), ("user", {"mumps_ordering": "qamd"}))
    }
    assert (
        infos["default"]["linear_solver"] == "mumps amd"
        and infos["default"]["ipopt_options"]["mumps_pivot_order"] == 0
    )
    assert (
        infos["user"]["linear_solver"] == "mumps qamd"
        and infos["user"]["ipopt_options"]["mumps_pivot_order"] == 6
    )


def test_every_formulation_default_is_a_valid_setting_of_every_ipopt_backend(registry):
    hinted = {name: registry.get("embedding", name).cls.SOLVER_HINTS for name in registry.names("embedding")}
    assert hinted["efe"] == {"linear_solver": "mumps", "mumps_ordering": "qamd"}
    for embedding, hints in hinted.items():
        for backend in ("casadi-ipopt", "pyomo-cyipopt"):
            entry = registry.get("backend", backend)
            if entry.availability():
                defaults = entry.cls.Config.defaults_for(hints)
                assert defaults == dict(hints), (embedding, backend)  # Ipopt's configs take every hint
                entry.cls(entry.cls.Config(**defaults)).preflight()


def test_an_embeddings_solver_hints_reach_the_backend_under_the_users_options(registry):
    """The backend layer knows no embedding: what an embedding asks for reaches Ipopt's options."""
    efe = {"name": "efe", "options": {"evaluator": "casadi"}}
    for options, ordering in (({}, 6), ({"mumps_ordering": "amd"}, 0)):
        experiment = assemble(
            experiment_config(
                {
                    "plant": "b1",
                    "surrogate": "pinn",
                    "embedding": efe,
                    "backend": {"name": "casadi-ipopt", "options": options},
                }
            ),
            registry,
        )
        assert experiment.backend.config.ipopt_options()["mumps_pivot_order"] == ordering


def test_a_bad_linear_solver_name_is_one_line_and_spral_without_its_environment_says_what_is_missing(
    registry, monkeypatch
):
    with pytest.raises(ConfigError, match=r"^backend.options.linear_solver: .*'mumps'") as info:
        build(
            {"plant": B1, "backend": {"name": "casadi-ipopt", "options": {"linear_solver": "mumpz"}}},
            registry,
        )
    assert "\n" not in str(info.value)
    monkeypatch.delenv("OMP_CANCELLATION", raising=False)
    monkeypatch.setenv("OMP_PROC_BIND", "TRUE")
    with pytest.warns(UserWarning, match=r"^backend 'casadi-ipopt': SPRAL wants OMP_CANCELLATION=TRUE set"):
        build(
            {"plant": B1, "backend": {"name": "casadi-ipopt", "options": {"linear_solver": "spral"}}},
            registry,
        )
