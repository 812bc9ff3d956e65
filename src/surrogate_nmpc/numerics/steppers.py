"""One sampling step of a plant's physics: the method of lines (RK45; CVODES over a whole horizon) and one
backward-Euler step, and their forms with exact sensitivities.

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


class MethodOfLinesHorizon:
    """The method-of-lines ODE integrated by CVODES (in CasADi) over a whole horizon in one call, with or
    without the exact derivatives of every step. Built once (the caller keeps it): the ODE is traced
    from the physics, and each horizon length gets its `mapaccum` once.

    Single shooting rolls the model out in every objective and constraint evaluation; one C++ call per
    horizon instead of one RK45 `solve_ivp` in Python per step is what makes it cheap. The derivatives
    A = d x_next/d x and B = d x_next/d u are integrated as states beside x (the variational equations
    A' = f_x A, B' = f_x B + f_u, from A = I, B = 0), which costs about half of CasADi's own integrator
    Jacobian. With these tolerances CVODES agrees with the RK45 plant step far below the controller's
    tolerances.
    """

    def __init__(self, plant, rtol: float = 1e-10, atol: float = 1e-10):
        import casadi as ca

        self.plant = plant
        n, m = plant.n_states, plant.n_inputs
        x_sym, u_sym = ca.SX.sym("x", n), ca.SX.sym("u", m)
        xs = np.array(ca.vertsplit(x_sym), dtype=object).reshape(plant.state_shape)
        us = np.array(ca.vertsplit(u_sym), dtype=object)
        ode = ca.vertcat(*plant.rhs(xs, us, ops_named("casadi")).ravel())
        a_sym, b_sym = ca.SX.sym("A", n, n), ca.SX.sym("B", n, m)
        f_x, f_u = ca.jacobian(ode, x_sym), ca.jacobian(ode, u_sym)
        options = {"reltol": rtol, "abstol": atol}
        dt = plant.config.dt
        step = ca.integrator("step", "cvodes", {"x": x_sym, "p": u_sym, "ode": ode}, 0.0, dt, options)
        variational = ca.integrator(
            "step_sensitivities",
            "cvodes",
            {
                "x": ca.vertcat(x_sym, ca.vec(a_sym), ca.vec(b_sym)),
                "p": u_sym,
                "ode": ca.vertcat(ode, ca.vec(ca.mtimes(f_x, a_sym)), ca.vec(ca.mtimes(f_x, b_sym) + f_u)),
            },
            0.0,
            dt,
            options,
        )
        x, u = ca.MX.sym("x", n), ca.MX.sym("u", m)
        z = variational(x0=ca.vertcat(x, ca.vec(ca.DM.eye(n)), ca.DM.zeros(n * m)), p=u)["xf"]
        self._steps = {
            False: ca.Function("step", [x, u], [step(x0=x, p=u)["xf"]]),
            True: ca.Function(
                "step_sensitivities",
                [x, u],
                [z[:n], ca.reshape(z[n : n + n * n], n, n), ca.reshape(z[n + n * n :], n, m)],
            ),
        }
        self._horizons = {}  # (sensitivities, n_steps) -> the step's mapaccum over n_steps

    def _call(self, sensitivities: bool, x0, u_steps):
        u_steps = np.asarray(u_steps, dtype=float)
        key = (sensitivities, len(u_steps))
        if key not in self._horizons:
            self._horizons[key] = self._steps[sensitivities].mapaccum(len(u_steps))
        try:
            out = self._horizons[key](np.asarray(x0, dtype=float).ravel(), u_steps.T)
        except RuntimeError as exc:
            raise PlantSimulationError(
                f"plant {self.plant.NAME}: CVODES failed over the horizon: {exc}"
            ) from None
        return [np.asarray(o) for o in (out if sensitivities else [out])]

    def states(self, x0, u_steps) -> np.ndarray:
        """x_0..x_P, shaped (P+1, fields, nodes), under the inputs u_steps (P, n_inputs)."""
        (x,) = self._call(False, x0, u_steps)
        return np.concatenate([np.asarray(x0, dtype=float).reshape(1, -1), x.T]).reshape(
            -1, *self.plant.state_shape
        )

    def sensitivities(self, x0, u_steps):
        """(x_0..x_P, d x_{k+1}/d x_k shaped (P, n_states, n_states), d x_{k+1}/d u_k shaped (P, n_states, n_inputs))."""
        n, m, steps = self.plant.n_states, self.plant.n_inputs, len(u_steps)
        x, a, b = self._call(True, x0, u_steps)
        states = np.concatenate([np.asarray(x0, dtype=float).reshape(1, -1), x.T])
        a = a.reshape(n, steps, n).transpose(1, 0, 2)
        b = b.reshape(n, steps, m).transpose(1, 0, 2)
        return states.reshape(-1, *self.plant.state_shape), a, b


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
