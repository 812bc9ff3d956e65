"""Benchmark 3, the steam reformer: constants and steady state against the spec, the plant's bounds and
simulator, and the mechanistic closed loop on CasADi and Pyomo."""

import dataclasses

import numpy as np
import pytest
from conftest import needs, read_jsonl, steps_array

from surrogate_nmpc import build
from surrogate_nmpc.errors import ConfigError, PlantSimulationError
from surrogate_nmpc.physics.ops import NUMPY_OPS
from surrogate_nmpc.physics.steam_reformer import (
    FORMATION_ENTHALPY,
    GAS_CONSTANT,
    HEAT_CAPACITY,
    REFERENCE_TEMPERATURE,
    STOICHIOMETRY,
    vant_hoff_coefficients,
)
from surrogate_nmpc.plants.steam_reformer import B3Config, SteamReformerPlant

T_CHECK = np.array([848.15])
#: the spec's check feed (CH4, H2O; H2 = 1.25 CH4 follows) and steady outlet with the Xu–Froment fits
CHECK_FEED = np.array([3.111, 9.333, 848.15])
CHECK_OUTLET = np.array([2.6605, 8.5102, 5.6125, 0.0782, 0.3723])


@pytest.fixture(scope="module")
def plant():
    return SteamReformerPlant()


def test_rate_and_adsorption_constants_match_the_spec_at_848_K(plant):
    got = [float(v[0]) for v in plant.physics.arrhenius(T_CHECK, NUMPY_OPS)]
    expected = [6.892, 143.45, 0.9707, 1.848, 7.81e-4, 0.1515, 0.6113]  # k1 k2 k3 K_CO K_H2 K_CH4 K_H2O
    np.testing.assert_allclose(got, expected, rtol=1e-3)


def test_equilibrium_constants_by_both_routes_at_848_K(plant):
    vant_hoff = np.array([float(k[0]) for k in plant.physics.equilibrium_constants(T_CHECK, NUMPY_OPS)])
    fits = dataclasses.replace(plant.physics, equilibrium="xu-froment-fit")
    fitted = np.array([float(k[0]) for k in fits.equilibrium_constants(T_CHECK, NUMPY_OPS)])
    np.testing.assert_allclose(fitted, [0.2188, 3.164, 0.692], rtol=2e-3)
    np.testing.assert_allclose(vant_hoff, [0.203, 2.92, 0.594], rtol=5e-3)
    assert np.all(np.abs(vant_hoff / fitted - 1) < 0.15)
    assert vant_hoff[2] == pytest.approx(vant_hoff[0] * vant_hoff[1], rel=1e-14)


def test_closed_form_vant_hoff_matches_the_integrals_done_numerically():
    """ln K(T) = -dG°/(R T0) + ∫ dH(T')/(R T'²) dT' with dH(T') = dH° + ∫ dCp, by quadrature."""
    from scipy.integrate import quad

    for reaction in STOICHIOMETRY[:2]:
        c, a, b, d = vant_hoff_coefficients(reaction)
        dcp = [sum(nu * cp[n] for nu, cp in zip(reaction, HEAT_CAPACITY)) for n in range(5)]
        dh0 = 1e3 * sum(nu * h for nu, h in zip(reaction, FORMATION_ENTHALPY))
        t0 = REFERENCE_TEMPERATURE

        def dh(t):
            return dh0 + quad(lambda s: sum(g * s**n for n, g in enumerate(dcp)), t0, t)[0]

        ln_k_t0 = c + a / t0 + b * np.log(t0) + sum(dn * t0 ** (n + 1) for n, dn in enumerate(d))
        for t in (600.0, 848.15, 1000.0):
            numeric = ln_k_t0 + quad(lambda s: dh(s) / (GAS_CONSTANT * s**2), t0, t)[0]
            closed = c + a / t + b * np.log(t) + sum(dn * t ** (n + 1) for n, dn in enumerate(d))
            assert closed == pytest.approx(numeric, rel=1e-10, abs=1e-10)


def test_steady_outlet_matches_the_spec():
    """The spec's outlet is the continuous-z limit; the 50-node upwind grid is first order in dz
    (0.3 % off for CO2), so the 1e-3 check runs on a fine grid and the benchmark grid gets 5e-3."""
    fine = SteamReformerPlant(B3Config(equilibrium="xu-froment-fit", n_nodes=500))
    np.testing.assert_allclose(fine.steady_state(CHECK_FEED)[:, -1], CHECK_OUTLET, rtol=1e-3)
    coarse = SteamReformerPlant(B3Config(equilibrium="xu-froment-fit"))
    x = coarse.steady_state(CHECK_FEED)
    np.testing.assert_allclose(x[:, -1], CHECK_OUTLET, rtol=5e-3)
    np.testing.assert_allclose(coarse.rhs(x, CHECK_FEED, NUMPY_OPS), 0, atol=1e-9)
    ch4_in = CHECK_FEED[0]
    assert 1 - x[0, -1] / ch4_in == pytest.approx(0.145, abs=2e-3)  # the spec's 14.5 % conversion


def test_state_bounds_are_positive_profiles_around_every_steady_state(plant):
    lo, hi = plant.state_bounds()
    assert lo.shape == hi.shape == plant.state_shape
    assert np.all(lo > 0) and np.all(hi > lo)
    u_lo, u_hi = plant.input_bounds()
    rng = np.random.default_rng(3)
    for u in rng.uniform(u_lo, u_hi, size=(3, 3)):
        x = plant.steady_state(u)
        assert np.all(x > lo) and np.all(x < hi)
    assert plant.state_bounds()[0] is not plant.state_bounds()[0]  # copies of the cached bounds


def test_initial_state_is_the_steady_state_at_the_nominal_input(plant):
    x0, u0 = plant.initial_state(), plant.initial_input()
    np.testing.assert_allclose(u0, [3.11, 9.33, 848.0])
    np.testing.assert_allclose(plant.rhs(x0, u0, NUMPY_OPS), 0, atol=1e-9)
    np.testing.assert_allclose(plant.simulate(x0, u0), x0, rtol=1e-9)
    lo, hi = plant.state_bounds()
    assert np.all(x0 > lo) and np.all(x0 < hi)


def test_simulator_solves_the_step_and_settles_at_the_new_steady_state(plant):
    x, u = plant.initial_state(), np.array([3.5, 10.0, 852.0])
    x1 = plant.simulate(x, u)
    np.testing.assert_allclose(plant.step_residual(x1, x, u, NUMPY_OPS), 0, atol=1e-8)
    for _ in range(25):  # 0.1 s, seven residence times
        x = plant.simulate(x, u)
    np.testing.assert_allclose(x, plant.steady_state(u), rtol=1e-8)


@needs("casadi")
def test_step_sensitivities_match_finite_differences(plant):
    x, u = plant.initial_state(), np.array([3.5, 10.0, 852.0])
    x_next, a, b = plant.simulate_with_sensitivities(x, u)
    np.testing.assert_allclose(x_next, plant.simulate(x, u), rtol=1e-12)
    for j, h in enumerate((1e-5, 1e-5, 1e-3)):
        du = np.zeros(3)
        du[j] = h
        fd = (plant.simulate(x, u + du) - plant.simulate(x, u - du)).ravel() / (2 * h)
        np.testing.assert_allclose(b[:, j], fd, rtol=1e-5, atol=1e-7 * np.abs(b[:, j]).max())
    dx = np.zeros(plant.n_states)
    dx[[7, 120, 249]] = 1e-6
    fd = (
        plant.simulate(x + dx.reshape(x.shape), u) - plant.simulate(x - dx.reshape(x.shape), u)
    ).ravel() / 2e-6
    np.testing.assert_allclose(a @ (dx / 1e-6), fd, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("u", [[-1.0, 9.33, 848.0], [3.11, 9.33, 0.0]])
def test_an_impossible_input_gives_a_plant_simulation_error(plant, u):
    with pytest.raises(
        PlantSimulationError, match=r"plant b3: the backward-Euler step did not converge under input"
    ):
        plant.simulate(plant.initial_state(), np.array(u))


def test_a_negative_feed_has_no_steady_state(plant):
    with pytest.raises(
        PlantSimulationError, match=r"plant b3: no steady state found at node 1 for input \[-1.0"
    ):
        plant.steady_state(np.array([-1.0, 9.33, 848.0]))


def test_config_names_the_bad_field():
    with pytest.raises(ConfigError, match="equilibrium"):
        build({"plant": {"name": "b3", "options": {"equilibrium": "tabulated"}}})
    with pytest.raises(ConfigError, match="K_CO"):
        build({"plant": {"name": "b3", "options": {"kinetics": {"K_CO": "large"}}}})


# ---- mechanistic closed loop ----------------------------------------------------------------------
#: Benchmark 3 with its H2 setpoint step brought forward to k = 3 (from 15): 10 steps see the step and
#: the rise after it
EARLY_STEP = {"name": "b3", "options": {"f_h2_out_setpoint_changes": [[3, 6.69]]}}


@pytest.fixture(scope="module")
def casadi_loop(tmp_path_factory, registry):
    if not registry.get("backend", "casadi-ipopt").availability():
        pytest.skip("casadi-ipopt unavailable")
    out = tmp_path_factory.mktemp("b3-casadi")
    summary = build({"plant": EARLY_STEP, "steps": 10}, registry).run(out)
    return summary, read_jsonl(out / "steps.jsonl")


@pytest.mark.slow
def test_mechanistic_closed_loop_tracks_the_hydrogen_setpoint_within_bounds(casadi_loop, plant):
    summary, steps = casadi_loop
    assert len(steps) == 10 and summary["n_failed"] == 0
    assert all(s["status"] == "optimal" for s in steps)
    assert summary["n_variables"] == 31 * 250 + 10 * 3
    x = np.array([s["x"] for s in steps])
    lo, hi = plant.state_bounds()
    assert np.all(x >= lo) and np.all(x <= hi)
    u = steps_array(steps, "u")
    u_lo, u_hi = plant.input_bounds()
    assert np.all(u >= u_lo - 1e-9) and np.all(u <= u_hi + 1e-9)
    h2 = steps_array(steps, "y")[:, 1]
    assert np.all(np.diff(h2[3:9]) > 0), h2  # rises at every step k = 4..8


@pytest.mark.slow
def test_pyomo_cyipopt_gives_the_casadi_closed_loop(casadi_loop, registry, plant, tmp_path):
    if not registry.get("backend", "pyomo-cyipopt").availability():
        pytest.skip("pyomo-cyipopt unavailable")
    build({"plant": EARLY_STEP, "backend": "pyomo-cyipopt", "steps": 3}, registry).run(tmp_path)
    steps, reference = read_jsonl(tmp_path / "steps.jsonl"), casadi_loop[1][:3]
    assert all(s["status"] == "optimal" for s in steps)
    for key in ("u", "y"):
        got, ref = steps_array(steps, key), steps_array(reference, key)
        np.testing.assert_allclose(got, ref, rtol=1e-4)
