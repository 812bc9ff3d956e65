"""The array physics is one function: numpy, torch, CasADi and Pyomo give the same residuals; the simulator agrees with it."""

import numpy as np
import pytest
from conftest import needs

from surrogate_nmpc.physics.ops import NUMPY_OPS, ops_for
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant, NonIsothermalPFRPlant
from surrogate_nmpc.plugins import load_registry

#: every registered plant, the installed plugins' too (plugins/cstr-cascade)
REGISTRY = load_registry()
PLANTS = [REGISTRY.get("plant", name).cls for name in REGISTRY.names("plant")]
PLANT_IDS = REGISTRY.names("plant")
#: plants whose real process is the method of lines integrated with RK45 (b3 is its own backward-Euler step) and
#: whose dt is small enough for the order test below: cstr-cascade's dt (F/V + k) = 0.75 shrinks its error only
#: 2.45x when dt halves (`surrogate_nmpc.testing` checks its predict_step against its simulator)
METHOD_OF_LINES_PLANTS = [IsothermalPFRPlant, NonIsothermalPFRPlant]


def random_point(plant, rng):
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    x_next = rng.uniform(lo, hi)
    x = rng.uniform(lo, hi)
    u = rng.uniform(u_lo, u_hi)
    return x_next, x, u


@needs("torch")
@pytest.mark.parametrize("plant_cls", PLANTS, ids=PLANT_IDS)
def test_torch_matches_numpy(plant_cls):
    import torch

    plant = plant_cls()
    rng = np.random.default_rng(0)
    batch = [random_point(plant, rng) for _ in range(8)]
    xn, x, u = (np.stack(parts) for parts in zip(*batch))
    ref = plant.step_residual(xn, x, u, NUMPY_OPS)
    got = plant.step_residual(*(torch.tensor(a, dtype=torch.float64) for a in (xn, x, u)))
    assert ops_for(torch.zeros(1)).name == "torch"
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-12)


@needs("casadi")
@pytest.mark.parametrize("plant_cls", PLANTS, ids=PLANT_IDS)
def test_casadi_matches_numpy(plant_cls):
    import casadi as ca

    plant = plant_cls()
    rng = np.random.default_rng(1)
    xn, x, u = random_point(plant, rng)
    syms = [ca.SX.sym(name, a.size) for name, a in (("xn", xn), ("x", x), ("u", u))]
    arrays = [np.array(ca.vertsplit(s), dtype=object).reshape(a.shape) for s, a in zip(syms, (xn, x, u))]
    assert ops_for(arrays[0]).name == "casadi"
    expr = plant.step_residual(*arrays)
    fn = ca.Function("r", syms, [ca.vertcat(*expr.ravel())])
    got = np.asarray(fn(xn.ravel(), x.ravel(), u.ravel())).reshape(xn.shape)
    ref = plant.step_residual(xn, x, u)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


@needs("pyomo")
@pytest.mark.parametrize("plant_cls", PLANTS, ids=PLANT_IDS)
def test_pyomo_matches_numpy(plant_cls):
    import pyomo.environ as pyo

    plant = plant_cls()
    rng = np.random.default_rng(2)
    values = random_point(plant, rng)
    m = pyo.ConcreteModel()
    arrays = []
    for name, a in zip(("xn", "x", "u"), values):
        var = pyo.Var(range(a.size), initialize=dict(enumerate(a.ravel())))
        m.add_component(name, var)
        arrays.append(np.array([var[i] for i in range(a.size)], dtype=object).reshape(a.shape))
    assert ops_for(arrays[0]).name == "pyomo"
    expr = plant.step_residual(*arrays)
    got = np.vectorize(pyo.value)(expr)
    np.testing.assert_allclose(got, plant.step_residual(*values), rtol=1e-12, atol=1e-12)


def test_b1_residual_by_hand():
    plant = IsothermalPFRPlant()
    x = np.linspace(0.2, 0.9, 10)[None, :]
    u = np.array([0.7, 0.4])
    upstream = np.concatenate([[0.7], x[0, :-1]])
    expected = -0.4 * (x[0] - upstream) / 0.1 - 1.0 * x[0] ** 2
    np.testing.assert_allclose(plant.rhs(x, u, NUMPY_OPS)[0], expected, rtol=1e-14)


@pytest.mark.parametrize("plant_cls", METHOD_OF_LINES_PLANTS)
def test_discrete_step_agrees_with_rk45_to_first_order(plant_cls):
    """Backward Euler has a local error O(dt^2): it shrinks by well over 2x (4x asymptotically) when dt halves.

    The input steps 5 % away from the initial one (clipped to its bounds), so the states move.
    """
    errors = []
    base = plant_cls()
    x0 = base.initial_state()
    u = np.clip(base.initial_input() * 1.05, *base.input_bounds())
    for dt in (base.config.dt, base.config.dt / 2):
        plant = plant_cls(base.Config(dt=dt))
        x_be = plant.predict_step(x0, u)
        x_rk = plant.simulate(x0, u)
        np.testing.assert_allclose(plant.step_residual(x_be, x0, u), 0, atol=1e-8)
        lo, hi = plant.state_bounds()
        errors.append(np.max(np.abs(x_be - x_rk) / (hi - lo)))
    assert errors[0] < 4e-2, errors  # normalized by each field's range
    assert 2.5 < errors[0] / errors[1] < 4.5, errors


def test_b2_initial_state_is_a_steady_state_inside_the_bounds():
    plant = NonIsothermalPFRPlant()
    x = plant.initial_state()
    np.testing.assert_allclose(plant.rhs(x, plant.initial_input(), NUMPY_OPS), 0, atol=1e-10)
    lo, hi = plant.state_bounds()
    assert np.all(x >= lo) and np.all(x <= hi)
    np.testing.assert_allclose(plant.simulate(x, plant.initial_input()), x, atol=1e-8)
