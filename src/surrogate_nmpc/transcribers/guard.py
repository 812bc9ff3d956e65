"""The guard against silently wrong physics: what a transcription constrains, compared with the plant's
own numpy `step_residual` at a few random points of the state and input box.

A transcriber that states the physics its own way (direct-dae replaces the plant's upwind differences
with pyomo.dae's derivatives) calls `compare_with_step_residual` at build time; a mismatch is refused
in one line naming the field and node where they differ most (`PhysicsMismatchError`). `check-plugin`
runs the same comparison as one of a plant's checks.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..errors import PhysicsMismatchError
from ..physics.ops import NUMPY_OPS

#: random points drawn (from `SEED`): a few, so that a build stays cheap
GUARD_POINTS = 3
SEED = 0
#: the difference allowed, relative to the largest numpy residual of the same field
GUARD_RTOL = 1e-8


def _box(lo, hi, centre, shape):
    """(lo, hi) broadcast to `shape`, an infinite side replaced by the centre's value ± (1 + |centre|)."""
    lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), shape) for b in (lo, hi))
    if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
        return lo, hi
    centre = np.broadcast_to(np.asarray(centre(), dtype=float), shape)
    width = 1.0 + np.abs(centre)
    return np.where(np.isfinite(lo), lo, centre - width), np.where(np.isfinite(hi), hi, centre + width)


def guard_points(plant, n: int = GUARD_POINTS, seed: int = SEED):
    """(x_next, x, u) batches of n points drawn uniformly inside the state and input bounds, always the same."""
    rng = np.random.default_rng(seed)
    lo, hi = _box(*plant.state_bounds(), plant.initial_state, plant.state_shape)
    u_lo, u_hi = _box(*plant.input_bounds(), plant.initial_input, (plant.n_inputs,))
    shape = (n, *plant.state_shape)
    return (
        rng.uniform(lo, hi, shape),
        rng.uniform(lo, hi, shape),
        rng.uniform(u_lo, u_hi, (n, plant.n_inputs)),
    )


def compare_with_step_residual(
    plant,
    stated: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    what: str,
    points=None,
    hint: str = "",
) -> float:
    """Evaluate `stated(x_next, x, u)` (one point, a residual shaped like the state) at `points` (by default
    `guard_points(plant)`) and compare it with `plant.step_residual`; returns the largest difference relative
    to each field's largest numpy residual, or raises `PhysicsMismatchError` naming the field and node."""
    xn, x, u = guard_points(plant) if points is None else points
    reference = np.asarray(plant.step_residual(xn, x, u, NUMPY_OPS), dtype=float)
    got = np.stack(
        [np.asarray(stated(a, b, c), dtype=float).reshape(plant.state_shape) for a, b, c in zip(xn, x, u)]
    )
    finite = np.where(np.isfinite(reference), np.abs(reference), 0.0)
    per_field = finite.max(axis=(0, 2))
    scale = np.maximum(per_field, max(1e-12 * per_field.max(), np.finfo(float).tiny))
    relative = np.abs(got - reference) / scale[None, :, None]
    # where both are the same non-finite value (outside where the physics is defined) they agree
    same = (got == reference) | (np.isnan(got) & np.isnan(reference))
    relative = np.where(same, 0.0, np.where(np.isnan(relative), np.inf, relative))
    worst = float(relative.max())
    if not worst <= GUARD_RTOL:
        k, f, v = (int(i) for i in np.unravel_index(np.argmax(relative), relative.shape))
        raise PhysicsMismatchError(
            f"{what} disagree with the step_residual of plant {plant.NAME!r}: field {plant.FIELDS[f]!r} at node {v} "
            f"differs by {worst:.3g} of that field's largest residual ({got[k, f, v]:.6g} against "
            f"{reference[k, f, v]:.6g} at a random point inside the bounds; tolerance {GUARD_RTOL:g}){hint}"
        )
    return worst


def stated_on(plant, ops) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None:
    """The plant's step residual as `ops`' expressions (CasADi traced once on SX symbols, Pyomo written once on
    variables of a scratch model), evaluated at one point; None for an array type it does not know."""
    if ops.name == "casadi":
        return _casadi_stated(plant, ops)
    if ops.name == "pyomo":
        return _pyomo_stated(plant, ops)
    return None


def _shapes(plant):
    return (("x_next", plant.state_shape), ("x", plant.state_shape), ("u", (plant.n_inputs,)))


def _casadi_stated(plant, ops):
    import casadi as ca

    symbols = [ca.SX.sym(name, int(np.prod(shape))) for name, shape in _shapes(plant)]
    arrays = [
        np.array(ca.vertsplit(s), dtype=object).reshape(shape)
        for s, (_, shape) in zip(symbols, _shapes(plant))
    ]
    residual = ca.Function("residual", symbols, [ca.vertcat(*np.ravel(plant.step_residual(*arrays, ops)))])

    def stated(x_next, x, u):
        return np.asarray(residual(*(np.ravel(a) for a in (x_next, x, u)))).reshape(plant.state_shape)

    return stated


def _pyomo_stated(plant, ops):
    import pyomo.environ as pyo

    model = pyo.ConcreteModel()
    variables, arrays = [], []
    for name, shape in _shapes(plant):
        n = int(np.prod(shape))
        var = pyo.Var(range(n))
        model.add_component(name, var)
        variables.append(var)
        arrays.append(np.array([var[i] for i in range(n)], dtype=object).reshape(shape))
    expression = np.asarray(plant.step_residual(*arrays, ops), dtype=object)

    def stated(x_next, x, u):
        for var, a in zip(variables, (x_next, x, u)):
            for i, value in enumerate(np.ravel(a)):
                var[i].set_value(float(value))
        return np.vectorize(pyo.value, otypes=[float])(expression)

    return stated
