"""Plant simulators built on a plant's `rhs`: method of lines (RK45) and one backward-Euler step."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root

from ..errors import PlantSimulationError
from ..interfaces.plant import Plant
from ..physics.ops import NUMPY_OPS, ops_named


def simulate_method_of_lines(plant, x: np.ndarray, u: np.ndarray, rtol: float = 1e-8, atol: float = 1e-10):
    """Integrate d(state)/dt = rhs(state, u) over one sampling time with RK45 (states = accumulated quantity)."""
    shape = plant.state_shape
    u = np.asarray(u, dtype=float)

    def f(_t, y):
        return plant.rhs(y.reshape(shape), u, NUMPY_OPS).ravel()

    sol = solve_ivp(f, (0.0, plant.config.dt), np.asarray(x, dtype=float).ravel(), method="RK45", rtol=rtol, atol=atol)
    if not sol.success:
        raise PlantSimulationError(f"plant {plant.NAME}: RK45 failed over one step: {sol.message}")
    return sol.y[:, -1].reshape(shape)


def solve_backward_euler_step(plant, x: np.ndarray, u: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Solve step_residual(x_next, x, u) = 0 for x_next, starting from x (a square nonlinear system)."""
    shape = plant.state_shape
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    scale = np.maximum(np.abs(x), 1e-12)

    def residual(y):
        return (plant.step_residual(y.reshape(shape), x, u, NUMPY_OPS) * plant.config.dt / scale).ravel()

    sol = root(residual, x.ravel(), method="hybr", tol=tol)
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise PlantSimulationError(f"plant {plant.NAME}: the backward-Euler step did not converge: {sol.message}")
    return sol.x.reshape(shape)


def _sensitivity_integrator(plant, rtol: float, atol: float):
    """CasADi's CVODES over one sampling time with forward sensitivities, built once per plant from the physics."""
    import casadi as ca

    cached = getattr(plant, "_sensitivity_integrator", None)
    if cached is None:
        x = ca.SX.sym("x", plant.n_states)
        u = ca.SX.sym("u", plant.n_inputs)
        xs = np.array(ca.vertsplit(x), dtype=object).reshape(plant.state_shape)
        us = np.array(ca.vertsplit(u), dtype=object)
        ode = ca.vertcat(*plant.rhs(xs, us, ops_named("casadi")).ravel())
        integrator = ca.integrator("step", "cvodes", {"x": x, "p": u, "ode": ode}, 0.0, plant.config.dt,
                                   {"reltol": rtol, "abstol": atol})
        cached = integrator.factory("step_sensitivities", ["x0", "p"], ["xf", "jac:xf:x0", "jac:xf:p"])
        plant._sensitivity_integrator = cached
    return cached


def simulate_method_of_lines_with_sensitivities(plant, x, u, rtol: float = 1e-10, atol: float = 1e-10):
    """One step of the method-of-lines ODE with its exact forward sensitivities (d x_next/d x, d x_next/d u).

    CVODES (in CasADi) integrates the variational equations in C; with these tolerances it agrees
    with the RK45 plant step far below the controller's tolerances, and it is several times faster
    than integrating the sensitivities with solve_ivp.
    """
    step = _sensitivity_integrator(plant, rtol, atol)
    try:
        x_next, a, b = step(np.asarray(x, dtype=float).ravel(), np.asarray(u, dtype=float))
    except RuntimeError as exc:
        raise PlantSimulationError(f"plant {plant.NAME}: CVODES with sensitivities failed over one step: {exc}") from None
    return np.asarray(x_next).reshape(plant.state_shape), np.asarray(a), np.asarray(b)


class MethodOfLinesPlant(Plant):
    """A plant whose real process is its own spatial discretization integrated with RK45."""

    def simulate(self, x, u):
        return simulate_method_of_lines(self, x, u)

    def simulate_with_sensitivities(self, x, u):
        return simulate_method_of_lines_with_sensitivities(self, x, u)
