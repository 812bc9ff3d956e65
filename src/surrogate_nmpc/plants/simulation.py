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
    """Solve step_residual(x_next, x, u) = 0 for x_next, starting from x (a square nonlinear system).

    Each equation is scaled to the relative change of its accumulated quantity over the step
    (residual * dt / |accumulation|), which is dimensionless whatever the plant's units; the solve
    is judged by that residual, since MINPACK reports "no good progress" when it stalls at round-off.
    """
    shape = plant.state_shape
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)

    def residual(y):
        return (plant.step_residual(y.reshape(shape), x, u, NUMPY_OPS) / scale).ravel()

    with np.errstate(all="ignore"):  # trial points may leave the physics' domain; judged below
        scale = np.maximum(np.abs(plant.accumulation(x, u, NUMPY_OPS)), 1e-12) / plant.config.dt
        sol = root(residual, x.ravel(), method="hybr", tol=tol)
    worst = np.max(np.abs(sol.fun)) if np.all(np.isfinite(sol.fun)) else np.inf
    if not np.all(np.isfinite(sol.x)) or not worst < 1e3 * tol:
        raise PlantSimulationError(
            f"plant {plant.NAME}: the backward-Euler step did not converge under input {u.tolist()} "
            f"(largest relative residual {worst:.3g}): {' '.join(sol.message.split())}"
        )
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


def _step_jacobians(plant):
    """CasADi function (x_next, x, u) -> (dR/dx_next, dR/dx, dR/du) of `step_residual`, built once per plant."""
    import casadi as ca

    cached = getattr(plant, "_step_jacobians", None)
    if cached is None:
        syms = [ca.SX.sym(name, n) for name, n in (("xn", plant.n_states), ("x", plant.n_states), ("u", plant.n_inputs))]
        xn, x, u = (np.array(ca.vertsplit(s), dtype=object) for s in syms)
        shape = plant.state_shape
        r = ca.vertcat(*plant.step_residual(xn.reshape(shape), x.reshape(shape), u, ops_named("casadi")).ravel())
        cached = ca.Function("step_jacobians", syms, [ca.jacobian(r, s) for s in syms])
        plant._step_jacobians = cached
    return cached


def solve_backward_euler_step_with_sensitivities(plant, x, u):
    """One backward-Euler step with d x_next/d x and d x_next/d u by the implicit function theorem.

    R(x_next, x, u) = 0 gives R_xn dx_next + R_x dx + R_u du = 0, so dx_next/dx = -R_xn^-1 R_x and
    dx_next/du = -R_xn^-1 R_u; the Jacobians come from the same physics, traced once in CasADi.
    """
    from scipy.sparse.linalg import splu

    x_next = solve_backward_euler_step(plant, x, u)
    r_xn, r_x, r_u = _step_jacobians(plant)(x_next.ravel(), np.ravel(x), np.ravel(u))
    sens = -splu(r_xn.sparse().tocsc()).solve(np.hstack([r_x.full(), r_u.full()]))  # R_xn is banded (upwind)
    return x_next, sens[:, : plant.n_states], sens[:, plant.n_states :]


class BackwardEulerPlant(Plant):
    """A plant whose real process is its own discrete model: the backward-Euler step solved each Δt."""

    def simulate(self, x, u):
        return solve_backward_euler_step(self, x, u)

    def simulate_with_sensitivities(self, x, u):
        return solve_backward_euler_step_with_sensitivities(self, x, u)
