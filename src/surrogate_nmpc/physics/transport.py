"""Transport along the grid, the helper a plant's `rhs` uses for d(field)/dz (built-in plants and plugins).

`upwind_difference` is the one finite difference the library knows how to state on every array type
and every transcription: `direct-dae` replaces it with pyomo.dae's own spatial derivative in the same
direction, so a plant that writes its convection with it is the same model on every transcriber.
"""

from __future__ import annotations

from numbers import Real

from .ops import ArrayOps


def upwind_difference(field, inlet, dz: float, ops: ArrayOps, direction: int = 1):
    """The first-order upwind difference of `field` (shaped (..., n_nodes)) along the flow.

    direction = +1: the flow goes toward higher node index, the inlet lies before node 0, and the
    result is (f_v - f_{v-1}) / dz with f_{-1} = inlet (about +df/dz).
    direction = -1: the flow goes toward lower node index, the inlet lies after the last node, and the
    result is (f_v - f_{v+1}) / dz with f_n = inlet (about -df/dz).

    Either way the convection term is `-speed * upwind_difference(...)` with a positive speed.
    `inlet` is shaped (..., 1) (an input column such as `u[..., 0:1]`) or is a number (a constant inlet,
    made into `ops.full_like(field[..., :1], inlet)`).
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, not {direction!r}")
    if isinstance(inlet, Real):
        inlet = ops.full_like(field[..., :1], float(inlet))
    if ops.ddz is not None:
        return ops.ddz(field, inlet, dz, direction)
    if direction == 1:
        upstream = ops.concat([inlet, field[..., :-1]])
    else:
        upstream = ops.concat([field[..., 1:], inlet])
    return (field - upstream) / dz
