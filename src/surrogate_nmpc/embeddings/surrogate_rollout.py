"""A torch surrogate rolled out over the horizon for single shooting; derivatives by reverse-mode
autograd (torch.func.jacrev) of every step at once, chained over the horizon. Import only inside
methods (torch)."""

from __future__ import annotations

import numpy as np
import torch
from torch.func import jacrev

from ..interfaces.embedding import RolloutModel, chained_sensitivities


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

    def rollout_jacobian(self, x0, u_steps, states=None):
        """The rollout (unless given), then every step's d x_{k+1}/d x_k and d x_{k+1}/d u_k in one reverse
        pass per state over all P steps at once (rows are independent, so the Jacobian of the rows' sum
        is each row's), chained: n_states backward passes, against one per entry of the rollout before."""
        u = torch.as_tensor(np.asarray(u_steps, dtype=float))
        if states is None:
            with torch.no_grad():
                states = self._rollout(torch.as_tensor(np.asarray(x0, dtype=float)), u)
        else:
            states = torch.as_tensor(np.asarray(states, dtype=float))
        a, b = jacrev(lambda x, v: self.network(x, v).sum(0), argnums=(0, 1))(states[:-1], u)
        steps, n = len(u), int(np.prod(self.state_shape))  # a: (*shape, P, *shape); b: (*shape, P, m)
        a = a.reshape(n, steps, n).permute(1, 0, 2).numpy()
        b = b.reshape(n, steps, -1).permute(1, 0, 2).numpy()
        return states.numpy(), chained_sensitivities(a, b, self.state_shape)
