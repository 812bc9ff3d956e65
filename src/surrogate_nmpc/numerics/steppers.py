"""One sampling step of a plant's physics: the method of lines (RK45) and one backward-Euler step,
and their forms with exact sensitivities.

`plant` is anything with a plant's physics: `rhs`, `accumulation`, `step_residual`, `state_shape`,
`n_states`, `n_inputs`, `config.dt` and `NAME` (for messages). Nothing from `interfaces` is
imported, so `Plant` itself can use these steppers.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root

from ..errors import PlantSimulationError
from ..physics.ops import NUMPY_OPS, ops_named


def simulate_method_of_lines(plant, x: np.ndarray, u: np.ndarray, rtol: float = 1e-8, atol: float = 1e-10):
    """Integrate d(state)/dt = rhs(state, u) over one sampling time with RK45 (states = accumulated quantity)."""
    shape = plant.state_shape
    u = np.asarray(u, dtype=float)

    def f(_t, y):
        return plant.rhs(y.reshape(shape), u, NUMPY_OPS).ravel()

    sol = solve_ivp(
        f, (0.0, plant.config.dt), np.asarray(x, dtype=float).ravel(), method="RK45", rtol=rtol, atol=atol
    )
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


def method_of_lines_sensitivities(plant, rtol: float = 1e-10, atol: float = 1e-10):
    """(x, u) -> (x_next, d x_next/d x, d x_next/d u): one step of the method-of-lines ODE with its exact
    forward sensitivities. Built once (the caller keeps it): the ODE is traced from the physics.

    CVODES (in CasADi) integrates the variational equations in C; with these tolerances it agrees
    with the RK45 plant step far below the controller's tolerances, and it is several times faster
    than integrating the sensitivities with solve_ivp.
    """
    import casadi as ca

    x_sym, u_sym = ca.SX.sym("x", plant.n_states), ca.SX.sym("u", plant.n_inputs)
    xs = np.array(ca.vertsplit(x_sym), dtype=object).reshape(plant.state_shape)
    us = np.array(ca.vertsplit(u_sym), dtype=object)
    ode = ca.vertcat(*plant.rhs(xs, us, ops_named("casadi")).ravel())
    integrator = ca.integrator(
        "step",
        "cvodes",
        {"x": x_sym, "p": u_sym, "ode": ode},
        0.0,
        plant.config.dt,
        {"reltol": rtol, "abstol": atol},
    )
    sensitivities = integrator.factory("step_sensitivities", ["x0", "p"], ["xf", "jac:xf:x0", "jac:xf:p"])

    def step(x, u):
        try:
            x_next, a, b = sensitivities(np.asarray(x, dtype=float).ravel(), np.asarray(u, dtype=float))
        except RuntimeError as exc:
            raise PlantSimulationError(
                f"plant {plant.NAME}: CVODES with sensitivities failed over one step: {exc}"
            ) from None
        return np.asarray(x_next).reshape(plant.state_shape), np.asarray(a), np.asarray(b)

    return step


def backward_euler_sensitivities(plant):
    """(x, u) -> (x_next, d x_next/d x, d x_next/d u): one backward-Euler step with its derivatives by the
    implicit function theorem. Built once (the caller keeps it): the Jacobians are traced from the physics.

    R(x_next, x, u) = 0 gives R_xn dx_next + R_x dx + R_u du = 0, so dx_next/dx = -R_xn^-1 R_x and
    dx_next/du = -R_xn^-1 R_u.
    """
    import casadi as ca
    from scipy.sparse.linalg import splu

    syms = [
        ca.SX.sym(name, n)
        for name, n in (("xn", plant.n_states), ("x", plant.n_states), ("u", plant.n_inputs))
    ]
    xn, xk, uk = (np.array(ca.vertsplit(s), dtype=object) for s in syms)
    shape = plant.state_shape
    r = ca.vertcat(
        *plant.step_residual(xn.reshape(shape), xk.reshape(shape), uk, ops_named("casadi")).ravel()
    )
    jacobians = ca.Function("step_jacobians", syms, [ca.jacobian(r, s) for s in syms])

    def step(x, u):
        x_next = solve_backward_euler_step(plant, x, u)
        r_xn, r_x, r_u = jacobians(x_next.ravel(), np.ravel(x), np.ravel(u))
        sens = -splu(r_xn.sparse().tocsc()).solve(
            np.hstack([r_x.full(), r_u.full()])
        )  # R_xn is banded (upwind)
        return x_next, sens[:, : plant.n_states], sens[:, plant.n_states :]

    return step
