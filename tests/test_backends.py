"""Every algebraic backend solves the same mechanistic NMPC to the same closed loop."""

import sys

import numpy as np
import pytest
from conftest import read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.testing import closed_loop_differences

#: (backend, transcriber) pairs of the agreement matrix; the meta-test below keeps it complete
MATRIX = [
    ("casadi-ipopt", "direct"),
    ("casadi-fatrop", "direct"),
    ("pyomo-cyipopt", "direct"),
    ("pyomo-casadi", "direct"),
    ("pyomo-nl", "direct"),
    ("pynumero", "direct"),
    ("pyomo-cyipopt", "direct-dae"),
    ("pyomo-casadi", "direct-dae"),
    ("pyomo-nl", "direct-dae"),
]
REFERENCE = ("casadi-ipopt", "direct")
#: algebraic backends whose solves are one iterate by design, and where their closed loops are checked
ITERATES = {"casadi-rti": "tests/test_rti.py bounds its closed-loop cost against casadi-ipopt's"}


def test_every_registered_algebraic_backend_and_transcriber_is_in_the_matrix(registry):
    algebraic = {
        n
        for n in registry.names("backend")
        if "algebraic-nlp" in registry.get("backend", n).cls.PROVIDES and n not in ITERATES
    }
    assert all(registry.get("backend", n).cls.REAL_TIME_ITERATES for n in ITERATES)
    transcribers = {
        n
        for n in registry.names("transcriber")
        if "algebraic-nlp" in registry.get("transcriber", n).cls.REQUIRES
    }
    assert algebraic == {b for b, _ in MATRIX}
    assert transcribers == {t for _, t in MATRIX}


#: each plant's closed loop: its setpoint change brought forward to step 8 (from 50) and 20 steps, so
#: the loops agree through the change and the settling after it, in a fraction of the paper's run
LOOPS = {
    "b1": {"name": "b1", "options": {"setpoint_changes": [[8, 0.3]]}},
    "b2": {"name": "b2", "options": {"t_out_setpoint_changes": [[8, 312.0]]}},
}
STEPS = 20


def _run(registry, plant, backend, transcriber, steps, out):
    entry = registry.get("backend", backend)
    availability = entry.availability()
    if not availability:
        pytest.skip(f"{backend}: {availability.reason}")
    experiment = {"plant": LOOPS[plant], "backend": backend, "transcriber": transcriber, "steps": steps}
    build(experiment, registry).run(out)
    return read_jsonl(out / "steps.jsonl")


def _assert_same_closed_loop(plant_name, steps, reference, registry):
    plant = registry.get("plant", plant_name).cls()
    assert all(s["status"] in ("optimal", "acceptable") for s in steps)
    assert len(steps) == len(reference)
    du, dy = closed_loop_differences(plant, steps, reference)  # the largest, relative to the bound ranges
    assert du < 1e-4 and dy < 1e-4, (du, dy)


@pytest.fixture(scope="module")
def references(tmp_path_factory, registry):
    cache = {}

    def get(plant, steps):
        if (plant, steps) not in cache:
            cache[plant, steps] = _run(
                registry, plant, *REFERENCE, steps, tmp_path_factory.mktemp(f"ref-{plant}")
            )
        return cache[plant, steps]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("backend, transcriber", [m for m in MATRIX if m != REFERENCE])
def test_benchmark_1_closed_loops_agree(backend, transcriber, registry, references, tmp_path):
    steps = _run(registry, "b1", backend, transcriber, STEPS, tmp_path)
    _assert_same_closed_loop("b1", steps, references("b1", STEPS), registry)


@pytest.mark.slow
@pytest.mark.parametrize("backend, transcriber", [m for m in MATRIX if m != REFERENCE])
def test_benchmark_2_closed_loops_agree(backend, transcriber, registry, references, tmp_path):
    steps = _run(registry, "b2", backend, transcriber, STEPS, tmp_path)
    _assert_same_closed_loop("b2", steps, references("b2", STEPS), registry)


def test_pynumero_reports_why_it_is_unavailable(registry):
    from surrogate_nmpc.backends.pynumero import asl_available

    availability = registry.get("backend", "pynumero").availability()
    if asl_available():
        assert availability.ok
    else:
        assert not availability and "pyomo build-extensions" in availability.reason


def test_backends_record_solver_version_and_options(registry, tmp_path):
    for backend in ("casadi-ipopt", "pyomo-cyipopt", "pyomo-casadi", "pyomo-nl"):
        if not registry.get("backend", backend).availability():
            continue
        loop = build(
            {"plant": "b1", "backend": {"name": backend, "options": {"tol": 1e-7}}, "steps": 1}, registry
        )
        summary = loop.run(tmp_path / backend)
        info = summary["solver"]
        assert info["ipopt_options"]["tol"] == 1e-7 and info["ipopt_options"]["max_iter"] == 3000
        assert any(k.endswith("version") for k in info), info


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt", "pyomo-casadi"])
def test_mumps_ordering_reaches_ipopt_and_gives_the_same_solution(registry, backend):
    """A named MUMPS ordering becomes Ipopt's mumps_pivot_order; it changes the factorization, not the optimum."""
    plans = {}
    for ordering in ("auto", "qamd"):
        loop = build(
            {
                "plant": "b1",
                "backend": {"name": backend, "options": {"mumps_ordering": ordering}},
                "steps": 1,
            },
            registry,
        )
        options = loop.problem.solver_info()["ipopt_options"]
        assert options.get("mumps_pivot_order") == (None if ordering == "auto" else 6)
        x0, u0 = loop.plant.initial_state(), loop.plant.initial_input()
        result, plan = loop.problem.solve(x0, loop.plant.setpoint(60), u0, loop.problem.initial_guess(x0, u0))
        assert result.status.success and result.iterations > 3
        plans[ordering] = plan.u
    np.testing.assert_allclose(plans["qamd"], plans["auto"], rtol=1e-6, atol=1e-8)
    with pytest.raises(Exception, match="mumps_ordering"):
        build(
            {"plant": "b1", "backend": {"name": backend, "options": {"mumps_ordering": "fastest"}}}, registry
        )


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt", "pyomo-casadi"])
def test_a_backend_is_made_without_a_solve_and_its_preflight_asks_ipopt_once_per_options(
    registry, monkeypatch, backend
):
    entry = registry.get("backend", backend)
    if not entry.availability():
        pytest.skip(entry.availability().reason)
    asked = []

    def probe(options):
        asked.append(options)
        return None

    name = "probe_cyipopt" if backend == "pyomo-cyipopt" else "probe_casadi_ipopt"
    monkeypatch.setattr(sys.modules[entry.cls.__module__], name, probe)
    first, second = entry.cls(), entry.cls()
    assert asked == []  # constructing one runs no solve
    first.preflight(), second.preflight()
    assert len(asked) == 1  # cached per options
    entry.cls(entry.cls.Config(tol=1e-5)).preflight()
    assert len(asked) == 2 and asked[1]["tol"] == 1e-5


def test_a_builder_provides_no_capability_its_backend_lacks_and_refuses_the_others_in_one_line(registry):
    for name in ("casadi-ipopt", "pyomo-cyipopt", "pyomo-nl"):
        entry = registry.get("backend", name)
        if not entry.availability():
            continue
        builder = entry.cls().new_builder()
        assert builder.PROVIDES <= entry.cls.PROVIDES, name
        refusals = {
            "matrix-equations": lambda: builder.add_matrix_equations("m", lambda a: a, np.zeros(1)),
            "pyomo": lambda: builder.model,
        }
        for tag, use in refusals.items():
            if tag in builder.PROVIDES:
                continue
            with pytest.raises(NotImplementedError, match=rf"^\w+ .*\(no '{tag}'\)$"):
                use()
