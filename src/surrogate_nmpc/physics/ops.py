"""The few non-arithmetic operations the physics needs, chosen by the array type.

Physics functions take arrays shaped (..., n_fields, n_nodes) for states and (..., n_inputs) for
inputs, use ordinary arithmetic plus `ops`, and so run unchanged on numpy floats (plant simulator),
torch tensors (training loss) and numpy object arrays of CasADi or Pyomo scalars (NLP constraints).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ArrayOps:
    name: str
    exp: Callable[[Any], Any]
    log: Callable[[Any], Any]
    sqrt: Callable[[Any], Any]
    concat: Callable[[Sequence[Any]], Any]  # along the last axis
    stack: Callable[[Sequence[Any]], Any]  # new axis before the last (fields axis)
    #: an array shaped like the given one with every entry the given number (a constant inlet); the
    #: default writes it as array * 0 + value, which every array type takes
    full_like: Callable[[Any, float], Any] = staticmethod(lambda array, value: array * 0 + value)
    #: the modelling layer's own upwind difference of a field along the flow, given the inlet value, the
    #: grid spacing and the direction (+1, -1), when it has one (pyomo.dae's DerivativeVar); None = the
    #: physics' own finite difference (`physics.transport.upwind_difference`)
    ddz: Callable[[Any, Any, float, int], Any] | None = None


def _elementwise(fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
    vectorized = np.frompyfunc(fn, 1, 1)

    def apply(a):
        return vectorized(a) if isinstance(a, np.ndarray) else fn(a)

    return apply


def _object_ops(name: str, exp, log, sqrt) -> ArrayOps:
    return ArrayOps(
        name=name,
        exp=_elementwise(exp),
        log=_elementwise(log),
        sqrt=_elementwise(sqrt),
        concat=lambda arrays: np.concatenate([np.asarray(a, dtype=object) for a in arrays], axis=-1),
        stack=lambda arrays: np.stack([np.asarray(a, dtype=object) for a in arrays], axis=-2),
        full_like=lambda array, value: np.full(np.shape(array), float(value), dtype=object),
    )


NUMPY_OPS = ArrayOps(
    name="numpy",
    exp=np.exp,
    log=np.log,
    sqrt=np.sqrt,
    concat=lambda arrays: np.concatenate(arrays, axis=-1),
    stack=lambda arrays: np.stack(arrays, axis=-2),
    full_like=lambda array, value: np.full(np.shape(array), value, dtype=np.result_type(array, float)),
)


def _torch_ops() -> ArrayOps:
    import torch

    return ArrayOps(
        name="torch",
        exp=torch.exp,
        log=torch.log,
        sqrt=torch.sqrt,
        concat=lambda arrays: torch.cat(list(arrays), dim=-1),
        stack=lambda arrays: torch.stack(list(arrays), dim=-2),
        full_like=lambda array, value: torch.full_like(array, float(value)),
    )


def _casadi_ops() -> ArrayOps:
    import casadi

    return _object_ops("casadi", casadi.exp, casadi.log, casadi.sqrt)


def _pyomo_ops() -> ArrayOps:
    import pyomo.environ as pyo

    return _object_ops("pyomo", pyo.exp, pyo.log, pyo.sqrt)


_FACTORIES = {"torch": _torch_ops, "casadi": _casadi_ops, "pyomo": _pyomo_ops}
_CACHE: dict[str, ArrayOps] = {"numpy": NUMPY_OPS}


def ops_named(name: str) -> ArrayOps:
    if name not in _CACHE:
        _CACHE[name] = _FACTORIES[name]()
    return _CACHE[name]


def ops_for(array: Any) -> ArrayOps:
    """Pick the ops for an array: torch tensor, float ndarray, or object ndarray of CasADi/Pyomo scalars."""
    module = type(array).__module__
    if module.startswith("torch"):
        return ops_named("torch")
    if isinstance(array, np.ndarray) and array.dtype == object:
        first = array.flat[0] if array.size else 0.0
        first_module = type(first).__module__
        if first_module.startswith("casadi"):
            return ops_named("casadi")
        if first_module.startswith("pyomo"):
            return ops_named("pyomo")
    return NUMPY_OPS
