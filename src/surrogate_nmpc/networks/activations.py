"""The activation functions a layer may use, each written once here for every form of the network.

Per activation: its numpy value (the reference forward pass), its torch value and its slope and
curvature (training, external-function derivatives), a Pyomo or CasADi expression (explicit constraints),
its range over an interval (bounds of full-space variables), its ONNX operator, and whether it is
twice continuously differentiable. Each formula is written once over an algebra's functions
(`_formula`), so the numpy, torch, Pyomo and CasADi forms cannot drift apart.

Parameters: `alpha` is LeakyReLU's negative slope, ELU's scale and Hardtanh's lower end; `beta` is
Hardtanh's upper end; the others ignore them.

The kinked ones (relu, leaky_relu, elu, selu, hardtanh: `KINKED`) are written through the positive
part p(z) = max(z, 0): relu = p, leaky_relu = αz + (1 − α)p, elu = p + α(exp(z − p) − 1), selu the
same scaled, hardtanh = lo + p(z − lo) − p(z − hi). Their derivatives are the ones on each side (at
exactly 0 the left-hand one, as torch's), which an interior-point solver cannot converge on over a
long horizon (docs/bring-your-own-network.md). `smoothed(sharpness)` replaces p by the softplus
p_s(z) = log(1 + exp(s z)) / s, at most log(2)/s above p (at z = 0), which makes every one of them
smooth; a full-space formulation may instead keep p exact as a complementarity variable (`positive`).

torch is imported inside functions only: plugin listing and numpy-only code import this module.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import numpy as np
from scipy.special import erf, expit, lambertw

from ..errors import UnsupportedNetworkError

#: default parameters of the parameterized activations (torch's and ONNX's defaults)
DEFAULT_ALPHA = {"leaky_relu": 0.01, "elu": 1.0, "hardtanh": -1.0}
DEFAULT_BETA = {"hardtanh": 1.0}
#: SELU's fixed constants (torch's and ONNX's)
SELU_ALPHA, SELU_SCALE = 1.6732632423543772, 1.0507009873554805
#: ONNX operator of each activation with one of its own (silu is x * Sigmoid(x); hardtanh is a Clip)
ONNX_OPS = {
    "tanh": "Tanh",
    "sigmoid": "Sigmoid",
    "softplus": "Softplus",
    "relu": "Relu",
    "leaky_relu": "LeakyRelu",
    "elu": "Elu",
    "selu": "Selu",
    "gelu": "Gelu",
    "gelu_tanh": "Gelu",
    "mish": "Mish",
    "hardtanh": "Clip",
}
#: the activations written through the positive part max(z, 0): no continuous second derivative
KINKED = frozenset({"relu", "leaky_relu", "elu", "selu", "hardtanh"})
NAMES = (
    "tanh",
    "sigmoid",
    "softplus",
    "relu",
    "leaky_relu",
    "elu",
    "silu",
    "selu",
    "gelu",
    "gelu_tanh",
    "mish",
    "hardtanh",
)
#: the ones that fall to a minimum and rise after it (the others are nondecreasing)
_DIPPING = frozenset({"silu", "gelu", "gelu_tanh", "mish"})
_GELU_TANH_C = math.sqrt(2 / math.pi)


@dataclass(frozen=True)
class _Algebra:
    """The elementary functions a formula needs, in one algebra (numpy, torch, Pyomo, CasADi)."""

    exp: Callable[[Any], Any]
    tanh: Callable[[Any], Any]
    softplus: Callable[[Any], Any]  # log(1 + exp(z)), without overflow
    sigmoid: Callable[[Any], Any]
    erf: Callable[[Any], Any] | None  # None: the algebra has none (Pyomo)
    positive: Callable[[Any], Any]  # max(z, 0)


def _numpy_algebra():
    return _Algebra(np.exp, np.tanh, lambda z: np.logaddexp(0.0, z), expit, erf, lambda z: np.maximum(z, 0.0))


def _torch_algebra():
    import torch

    def softplus(z):
        """log(1 + e^z) on either side of 0 with nothing that overflows, exact derivatives up to the
        second at 0 too (logaddexp's second derivative is 0/0 where exp underflows)."""
        return torch.where(
            z > 0, z + torch.log1p(torch.exp(-z.clamp(min=0))), torch.log1p(torch.exp(z.clamp(max=0)))
        )

    return _Algebra(torch.exp, torch.tanh, softplus, torch.sigmoid, torch.erf, torch.relu)


def _symbolic_algebra(exp, tanh, log, erf_function=None):
    """Pyomo's or CasADi's: softplus as max(z, 0) + log(1 + exp(-|z|)) (no overflow at large z), the
    positive part as (z + |z|) / 2 (the backends differentiate each side of the kink)."""

    def softplus(z):
        return (z + abs(z)) / 2 + log(1 + exp(-abs(z)))

    return _Algebra(
        exp, tanh, softplus, lambda z: 1 / (1 + exp(-z)), erf_function, lambda z: (z + abs(z)) / 2
    )


@dataclass(frozen=True)
class Activation:
    """One activation with its parameters: what a layer stores and every formulation reads.
    `sharpness`: the kinked ones with their positive part smoothed (`smoothed`); None: exact."""

    name: str
    alpha: float | None = None
    beta: float | None = None
    sharpness: float | None = None

    def __post_init__(self):
        if self.name not in NAMES:
            raise ValueError(f"unknown activation {self.name!r}; supported: {', '.join(NAMES)}")
        if self.alpha is None and self.name in DEFAULT_ALPHA:
            object.__setattr__(self, "alpha", DEFAULT_ALPHA[self.name])
        if self.beta is None and self.name in DEFAULT_BETA:
            object.__setattr__(self, "beta", DEFAULT_BETA[self.name])
        if self.name == "hardtanh" and not self.alpha < self.beta:
            raise ValueError(f"hardtanh needs min < max, got {self.alpha:g} and {self.beta:g}")
        if self.sharpness is not None and not (self.name in KINKED and self.sharpness > 0):
            raise ValueError(
                f"a sharpness smooths a kinked activation ({', '.join(sorted(KINKED))}), not {self.name}"
            )

    def __str__(self):
        if self.name == "hardtanh":
            text = f"hardtanh(min={self.alpha:g}, max={self.beta:g})"
        elif self.name in DEFAULT_ALPHA:
            text = f"{self.name}(alpha={self.alpha:g})"
        else:
            text = self.name
        return text if self.sharpness is None else f"{text} smoothed (sharpness {self.sharpness:g})"

    @property
    def a(self) -> float:
        """alpha as a number (0 for the activations without one)."""
        return 0.0 if self.alpha is None else self.alpha

    @property
    def kinked(self) -> bool:
        """Written through max(z, 0) (relu, leaky_relu, elu, selu, hardtanh), smoothed or not."""
        return self.name in KINKED

    @property
    def smooth(self) -> bool:
        """Twice continuously differentiable: not kinked, or kinked and smoothed."""
        return not self.kinked or self.sharpness is not None

    def smoothed(self, sharpness: float) -> Activation:
        """The same activation with max(z, 0) replaced by log(1 + exp(s z)) / s; itself if not kinked."""
        return replace(self, sharpness=float(sharpness)) if self.kinked else self

    @property
    def smoothing_gap(self) -> float:
        """The largest |smoothed − exact| over all z: log(2)/s per positive part, times the slope on it
        ((1 − α) for leaky_relu, the scale for selu, two parts for hardtanh); 0 when exact."""
        if self.sharpness is None:
            return 0.0
        per_part = math.log(2) / self.sharpness
        weight = {"leaky_relu": abs(1 - self.a), "selu": SELU_SCALE, "hardtanh": 2.0}.get(self.name, 1.0)
        # elu's exp(z - p) is 1-Lipschitz in p where z - p <= 0, so it moves at most alpha times what p moves
        weight *= {"elu": 1 + abs(self.a), "selu": 1 + SELU_ALPHA}.get(self.name, 1.0)
        return per_part * weight

    @property
    def lipschitz(self) -> float:
        """The largest slope of the activation (exact or smoothed), for error bounds through a network."""
        if self.name in ("tanh", "relu", "softplus", "hardtanh"):
            return 1.0
        if self.name == "sigmoid":
            return 0.25
        if self.name in ("leaky_relu", "elu"):
            return max(1.0, abs(self.a))
        if self.name == "selu":
            return SELU_SCALE * SELU_ALPHA
        return 1.2  # silu (1.0998), gelu (1.129), gelu_tanh (1.129), mish (1.088)

    # ---- the formula, once ------------------------------------------------------------------
    def _formula(self, z, algebra: _Algebra, positive=None):
        """The activation of z in `algebra`; `positive`: max(z, 0) given by the caller (a full-space
        complementarity variable) instead of computed."""
        a, name = self.a, self.name
        if name == "tanh":
            return algebra.tanh(z)
        if name == "sigmoid":
            return algebra.sigmoid(z)
        if name == "softplus":
            return algebra.softplus(z)
        if name == "silu":
            return z * algebra.sigmoid(z)
        if name == "mish":
            return z * algebra.tanh(algebra.softplus(z))
        if name == "gelu":
            if algebra.erf is None:
                raise UnsupportedNetworkError(
                    "gelu (the erf form) has no expression in Pyomo, which has no erf; use the tanh "
                    "approximation (GELU(approximate='tanh')), efe, or an embedding on casadi-ipopt"
                )
            return 0.5 * z * (1 + algebra.erf(z / math.sqrt(2)))
        if name == "gelu_tanh":
            return 0.5 * z * (1 + algebra.tanh(_GELU_TANH_C * (z + 0.044715 * z * z * z)))

        s = self.sharpness

        def part(v):
            return algebra.positive(v) if s is None else algebra.softplus(s * v) / s

        if name == "hardtanh":
            return a + part(z - a) - part(z - self.beta)
        p = part(z) if positive is None else positive
        if name == "relu":
            return p
        if name == "leaky_relu":
            return a * z + (1 - a) * p
        if name == "elu":
            return p + a * (algebra.exp(z - p) - 1)  # z - max(z, 0) = min(z, 0)
        return SELU_SCALE * (p + SELU_ALPHA * (algebra.exp(z - p) - 1))  # selu

    # ---- numpy -----------------------------------------------------------------------------
    def numpy(self, z: np.ndarray) -> np.ndarray:
        return self._formula(np.asarray(z, dtype=float), _numpy_algebra())

    # ---- torch -----------------------------------------------------------------------------
    def torch(self, z):
        return self._formula(z, _torch_algebra())

    def with_derivatives(self, z):
        """(value, slope, curvature) at the pre-activation z, torch tensors: closed forms for the common
        ones (the EFE forward pass needs all three), torch's double backward for the others."""
        import torch

        a, s = self.a, self.sharpness
        if self.name == "tanh":
            t = torch.tanh(z)
            slope = 1 - t * t
            return t, slope, -2 * t * slope
        if self.name == "sigmoid":
            g = torch.sigmoid(z)
            slope = g * (1 - g)
            return g, slope, slope * (1 - 2 * g)
        if self.name == "softplus":
            g = torch.sigmoid(z)
            return self.torch(z), g, g * (1 - g)
        if self.name == "silu":
            g = torch.sigmoid(z)
            slope = g * (1 + z * (1 - g))
            return z * g, slope, g * (1 - g) * (2 + z * (1 - 2 * g))
        if self.name in ("relu", "leaky_relu"):
            low = 0.0 if self.name == "relu" else a
            if s is None:
                value = self.torch(z)
                return (
                    value,
                    torch.where(z > 0, torch.ones_like(z), torch.full_like(z, low)),
                    torch.zeros_like(z),
                )
            g = torch.sigmoid(s * z)  # the smoothed positive part's slope
            return self.torch(z), low + (1 - low) * g, (1 - low) * s * g * (1 - g)
        if self.name == "elu" and s is None:
            e = a * torch.exp(torch.clamp(z, max=0.0))
            return (
                self.torch(z),
                torch.where(z > 0, torch.ones_like(z), e),
                torch.where(z > 0, torch.zeros_like(z), e),
            )
        with torch.enable_grad():
            v = z.detach().requires_grad_(True)
            value = self.torch(v)
            (slope,) = torch.autograd.grad(value.sum(), v, create_graph=True)
            (curvature,) = torch.autograd.grad(slope.sum(), v, allow_unused=True)
        curvature = torch.zeros_like(z) if curvature is None else curvature
        return value.detach(), slope.detach(), curvature.detach()

    # ---- Pyomo and CasADi (explicit constraints) ---------------------------------------------
    def pyomo(self, z, positive=None):
        """The activation as one Pyomo expression of z. The kinked ones are smooth functions of z and
        `positive` = max(z, 0), which is by default written with abs() (reduced space; the backends
        differentiate each side of the kink), or smoothed (`sharpness`), or is a variable the caller
        constrains to max(z, 0) (full space: a complementarity, `networks.omlt_writer`)."""
        import pyomo.environ as pyo

        return self._formula(z, _symbolic_algebra(pyo.exp, pyo.tanh, pyo.log), positive)

    def casadi(self, z, positive=None):
        """The same expression as `pyomo`, elementwise on a CasADi SX/MX matrix z (`positive` likewise)."""
        import casadi as ca

        return self._formula(z, _symbolic_algebra(ca.exp, ca.tanh, ca.log, ca.erf), positive)

    @property
    def in_pyomo(self) -> bool:
        """Whether Pyomo can write it: all but gelu's erf form (Pyomo has no erf)."""
        return self.name != "gelu"

    @property
    def single_kink(self) -> bool:
        """Kinked through max(z, 0) of z itself (one complementarity variable per neuron can hold it)."""
        return self.kinked and self.name != "hardtanh"

    def interval(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the activation over lo <= z <= hi (finite arrays), for a full-space formulation's
        post-activation variables. All are nondecreasing but silu, gelu, gelu_tanh and mish, which
        fall to one minimum and rise after it."""
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        f_lo, f_hi = self.numpy(lo), self.numpy(hi)
        if self.name not in _DIPPING:
            return f_lo, f_hi
        at, least = _minimum(self.name)
        low = np.where((lo < at) & (at < hi), least, np.minimum(f_lo, f_hi))
        return low, np.maximum(f_lo, f_hi)


@cache
def _minimum(name: str) -> tuple[float, float]:
    """(where, value) of the minimum of a dipping activation: silu's in closed form (Lambert's W),
    the others' to machine precision by a bounded scalar search."""
    if name == "silu":
        w = float(lambertw(np.exp(-1.0)).real)
        return -1 - w, -w
    from scipy.optimize import minimize_scalar

    f = Activation(name).numpy
    found = minimize_scalar(
        lambda z: float(f(np.array(z))), bounds=(-3.0, 0.0), method="bounded", options={"xatol": 1e-12}
    )
    # the minimum's value is flat to second order, so a tiny margin keeps the bound below it
    return float(found.x), float(found.fun) - 1e-12
