"""Values and exact derivatives of a torch one-step surrogate, batched over the steps of a horizon.

The step map F(x_k, u_k) = x_{k+1} is the same network at every step, so the Jacobian of the
horizon's equations x_{k+1} - F(x_k, u_k) = 0 is block sparse and the Hessian of their
multiplier-weighted sum is block diagonal over steps: one `vmap` of a per-step `jacrev` /
`hessian` gives every block in one call. `dense_*` differentiate the whole horizon at once
(the reference study's way) and exist as the reference the structured results are checked against.

Imports torch at module level: import this module only inside methods.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.func import hessian, jacrev, vmap


def _as_tensor(a):
    return torch.as_tensor(np.asarray(a, dtype=float), dtype=torch.float64)


class DenseNetwork(torch.nn.Module):
    """The network of a flat, dense-only `NetworkDescription` (`dense_equivalent()`), as plain matrix products.

    The same function as the trained module to rounding; convolutions become banded matrices, whose
    derivatives batch under `vmap` (the sliding-window `unfold` of a Conv1d has no batching rule for
    its backward pass and falls back to a slow loop)."""

    def __init__(self, description):
        super().__init__()
        from ..surrogates.network import TORCH_ACTIVATIONS

        self.state_shape = tuple(description.state_shape)
        s = description.scaling
        self.lo = _as_tensor(np.concatenate([s.x_lo.ravel(), s.u_lo]))
        self.hi = _as_tensor(np.concatenate([s.x_hi.ravel(), s.u_hi]))
        self.out_lo, self.out_hi = _as_tensor(s.x_lo.ravel()), _as_tensor(s.x_hi.ravel())
        self.weights = [_as_tensor(layer.weight) for layer in description.layers]
        self.biases = [_as_tensor(layer.bias) for layer in description.layers]
        self.activations = [None if layer.activation is None else TORCH_ACTIVATIONS[layer.activation] for layer in description.layers]

    def forward(self, x, u):
        r = 2 * (torch.cat([x.flatten(1), u], dim=1) - self.lo) / (self.hi - self.lo) - 1
        for w, b, act in zip(self.weights, self.biases, self.activations):
            r = r @ w.T + b
            if act is not None:
                r = act(r)
        return (self.out_lo + (r + 1) * (self.out_hi - self.out_lo) / 2).reshape(-1, *self.state_shape)


class StepDerivatives:
    """`network(x (B, fields, nodes), u (B, inputs)) -> x_next` in float64, differentiated per step."""

    def __init__(self, network, state_shape, n_inputs):
        self.network = network
        self.state_shape = tuple(state_shape)
        self.n_x = int(np.prod(state_shape))
        self.n_u = n_inputs
        network.requires_grad_(False)

        def step(z):  # one sample: z = (x flat, u) -> x_next flat
            x = z[: self.n_x].reshape(1, *self.state_shape)
            return network(x, z[None, self.n_x :]).reshape(-1)

        self._step = step
        self._jac = vmap(jacrev(step))
        self._hess = vmap(hessian(lambda z, lam: torch.dot(lam, step(z))), in_dims=(0, 0))

    def stacked(self, x, u):
        """z_k = (x_k flat, u_k) for every step, as one (P, n_x + n_u) tensor."""
        x, u = _as_tensor(x), _as_tensor(u)
        return torch.cat([x.reshape(len(x), -1), u.reshape(len(u), -1)], dim=1)

    def values(self, x, u) -> np.ndarray:
        """x_{k+1} for every step, shaped (P, n_x)."""
        with torch.no_grad():
            return self.network(_as_tensor(x).reshape(-1, *self.state_shape), _as_tensor(u)).reshape(len(x), -1).numpy()

    def jacobians(self, x, u) -> np.ndarray:
        """d x_{k+1} / d (x_k, u_k) for every step, shaped (P, n_x, n_x + n_u)."""
        return self._jac(self.stacked(x, u)).numpy()

    def hessians(self, x, u, multipliers) -> np.ndarray:
        """d^2 (lambda_k . x_{k+1}) / d (x_k, u_k)^2 for every step, shaped (P, n_z, n_z)."""
        return self._hess(self.stacked(x, u), _as_tensor(multipliers)).numpy()

    # ---- the paper's way: derivatives of the whole horizon's residual vector --------------
    def dense_jacobian(self, residual, y) -> np.ndarray:
        """jacrev of residual(y) over the full variable vector y."""
        return jacrev(residual)(_as_tensor(y)).numpy()

    def dense_hessian(self, residual, y, multipliers) -> np.ndarray:
        lam = _as_tensor(multipliers)
        return hessian(lambda v: torch.dot(lam, residual(v)))(_as_tensor(y)).numpy()
