"""The activation functions a layer may use, each written once here for every form of the network.

Per activation: its numpy value (the reference forward pass), its torch value and its slope and
curvature (training, external-function derivatives), a Pyomo or CasADi expression (explicit constraints),
its range over an interval (bounds of full-space variables), its ONNX operator, and whether it is
twice continuously differentiable. `alpha` is
the parameter of the parameterized ones (LeakyReLU's negative slope, ELU's scale); the others
ignore it. The piecewise-linear ones (relu, leaky_relu) and elu are not C2: their derivatives
are the ones on each side (at exactly 0 the left-hand one, as torch's), and their curvature is 0 except
elu's on the negative side; an interior-point solver gets them as they are (docs/surrogates.md).

torch is imported inside functions only: plugin listing and numpy-only code import this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import expit, lambertw

#: default alpha of the parameterized activations (torch's and ONNX's defaults)
DEFAULT_ALPHA = {"leaky_relu": 0.01, "elu": 1.0}
#: ONNX operator of each activation (silu has none of its own: ONNX writes it as x * Sigmoid(x))
ONNX_OPS = {
    "tanh": "Tanh",
    "sigmoid": "Sigmoid",
    "softplus": "Softplus",
    "relu": "Relu",
    "leaky_relu": "LeakyRelu",
    "elu": "Elu",
}
#: the activations without continuous second derivatives
NONSMOOTH = frozenset({"relu", "leaky_relu", "elu"})
NAMES = ("tanh", "sigmoid", "softplus", "relu", "leaky_relu", "elu", "silu")


@dataclass(frozen=True)
class Activation:
    """One activation with its parameter: what a layer stores and every formulation reads."""

    name: str
    alpha: float | None = None

    def __post_init__(self):
        if self.name not in NAMES:
            raise ValueError(f"unknown activation {self.name!r}; supported: {', '.join(NAMES)}")
        if self.alpha is None and self.name in DEFAULT_ALPHA:
            object.__setattr__(self, "alpha", DEFAULT_ALPHA[self.name])

    def __str__(self):
        return self.name if self.name not in DEFAULT_ALPHA else f"{self.name}(alpha={self.alpha:g})"

    # ---- numpy -----------------------------------------------------------------------------
    def numpy(self, z: np.ndarray) -> np.ndarray:
        a = self.alpha
        if self.name == "tanh":
            return np.tanh(z)
        if self.name == "sigmoid":
            return expit(z)
        if self.name == "softplus":  # log(1 + e^z) without overflow
            return np.logaddexp(0.0, z)
        if self.name == "relu":
            return np.maximum(z, 0.0)
        if self.name == "leaky_relu":
            return np.where(z > 0, z, a * z)
        if self.name == "elu":
            return np.where(z > 0, z, a * np.expm1(np.minimum(z, 0.0)))
        return z * expit(z)  # silu

    # ---- torch -----------------------------------------------------------------------------
    def torch(self, z):
        import torch

        a = self.alpha
        if self.name == "tanh":
            return torch.tanh(z)
        if self.name == "sigmoid":
            return torch.sigmoid(z)
        if self.name == "softplus":  # the same formula as the numpy one
            return torch.logaddexp(z, torch.zeros_like(z))
        if self.name == "relu":
            return torch.relu(z)
        if self.name == "leaky_relu":
            return torch.where(z > 0, z, a * z)
        if self.name == "elu":
            return torch.where(z > 0, z, a * torch.expm1(torch.clamp(z, max=0.0)))
        return z * torch.sigmoid(z)  # silu

    def with_derivatives(self, z):
        """(value, slope, curvature) at the pre-activation z, torch tensors; tanh and sigmoid share
        one evaluation among the three (the EFE forward pass needs all of them)."""
        import torch

        a = self.alpha
        if self.name == "tanh":
            t = torch.tanh(z)
            slope = 1 - t * t
            return t, slope, -2 * t * slope
        if self.name == "sigmoid":
            s = torch.sigmoid(z)
            slope = s * (1 - s)
            return s, slope, slope * (1 - 2 * s)
        value = self.torch(z)
        if self.name == "softplus":
            s = torch.sigmoid(z)
            return value, s, s * (1 - s)
        if self.name in ("relu", "leaky_relu"):
            negative = torch.zeros_like(z) if self.name == "relu" else torch.full_like(z, a)
            return value, torch.where(z > 0, torch.ones_like(z), negative), torch.zeros_like(z)
        if self.name == "elu":
            e = a * torch.exp(torch.clamp(z, max=0.0))
            return (
                value,
                torch.where(z > 0, torch.ones_like(z), e),
                torch.where(z > 0, torch.zeros_like(z), e),
            )
        s = torch.sigmoid(z)  # silu
        slope = s * (1 + z * (1 - s))
        return value, slope, s * (1 - s) * (2 + z * (1 - 2 * s))

    # ---- Pyomo and CasADi (explicit constraints) ---------------------------------------------
    def pyomo(self, z, positive=None):
        """The activation as one Pyomo expression of z. relu, leaky_relu and elu are smooth functions
        of z and `positive` = max(z, 0), which is by default written with abs() (reduced space; the
        backends differentiate each side of the kink) or is a variable the caller constrains to
        max(z, 0) (full space: a complementarity, `networks.omlt_writer`)."""
        import pyomo.environ as pyo

        return self._symbolic(z, positive, pyo.exp, pyo.tanh, pyo.log)

    def casadi(self, z, positive=None):
        """The same expression as `pyomo`, elementwise on a CasADi SX/MX matrix z (`positive` likewise)."""
        import casadi as ca

        return self._symbolic(z, positive, ca.exp, ca.tanh, ca.log)

    def _symbolic(self, z, positive, exp, tanh, log):
        """The formula `pyomo` and `casadi` share, written once over the modelling layer's functions."""
        a = self.alpha
        if self.name == "tanh":
            return tanh(z)
        if self.name == "sigmoid":
            return 1 / (1 + exp(-z))
        if self.name == "softplus":
            return log(1 + exp(z))
        if self.name == "silu":
            return z / (1 + exp(-z))
        if positive is None:
            positive = (z + abs(z)) / 2
        if self.name == "relu":
            return positive
        if self.name == "leaky_relu":
            return a * z + (1 - a) * positive
        return positive + a * (exp(z - positive) - 1)  # elu: z - max(z, 0) = min(z, 0)

    def interval(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the activation over lo <= z <= hi (finite arrays), for a full-space formulation's
        post-activation variables. All are nondecreasing but silu, which falls to its minimum
        -W(1/e) at z = -1 - W(1/e) (W: Lambert's) and rises after it."""
        f_lo, f_hi = self.numpy(np.asarray(lo, dtype=float)), self.numpy(np.asarray(hi, dtype=float))
        if self.name != "silu":
            return f_lo, f_hi
        w = lambertw(np.exp(-1.0)).real
        low = np.where((lo < -1 - w) & (-1 - w < hi), -w, np.minimum(f_lo, f_hi))
        return low, np.maximum(f_lo, f_hi)

    @property
    def smooth(self) -> bool:
        return self.name not in NONSMOOTH
