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
