"""A torch surrogate rolled out over the horizon for single shooting; derivatives by reverse-mode
autograd through the whole rollout (torch.func.jacrev). Import only inside methods (torch)."""

from __future__ import annotations

import numpy as np
import torch
from torch.func import jacrev

from ..interfaces.embedding import RolloutModel


class SurrogateRollout(RolloutModel):
    def __init__(self, network, state_shape):
        self.network = network.requires_grad_(False)
        self.state_shape = tuple(state_shape)

    def _rollout(self, x0, u_steps):
        xs = [x0]
        for k in range(u_steps.shape[0]):
            xs.append(self.network(xs[-1][None], u_steps[k : k + 1])[0])
        return torch.stack(xs)

    def rollout(self, x0, u_steps):
        with torch.no_grad():
            return self._rollout(
                torch.as_tensor(np.asarray(x0, dtype=float)),
                torch.as_tensor(np.asarray(u_steps, dtype=float)),
            ).numpy()

    def rollout_jacobian(self, x0, u_steps):
        x0 = torch.as_tensor(np.asarray(x0, dtype=float))
        u = torch.as_tensor(np.asarray(u_steps, dtype=float))
        states = self._rollout(x0, u)
        jac = jacrev(lambda v: self._rollout(x0, v))(u)  # (P+1, fields, nodes, P, n_inputs)
        return states.detach().numpy(), jac.numpy()
