"""A torch surrogate rolled out over the horizon for single shooting and the condensed transcription.
Where the network allows it (elementwise activations) the rollout and its sensitivities run layer by
layer (`StepDerivatives`, what EFE uses), the sensitivities in forward mode along the inputs applied
so far; otherwise every step's derivatives come from reverse-mode autograd (torch.func.jacrev) at
once, chained over the horizon. Import only inside methods (torch)."""

from __future__ import annotations

import numpy as np
import torch
from torch.func import jacrev

from ..interfaces.embedding import RolloutModel, chained_sensitivities


class SurrogateRollout(RolloutModel):
    def __init__(self, network, state_shape, derivatives=None):
        self.network = network.requires_grad_(False)
        self.state_shape = tuple(state_shape)
        #: `StepDerivatives` of the same network where it is structured (elementwise activations)
        self.derivatives = derivatives if derivatives is not None and derivatives.structured else None

    def _rollout(self, x0, u_steps):
        xs = [x0]
        d = self.derivatives
        for k in range(u_steps.shape[0]):
            if d is None:
                xs.append(self.network(xs[-1][None], u_steps[k : k + 1])[0])
            else:  # layer by layer: a convolution stays one, not its dense matrix
                z = torch.cat([xs[-1].reshape(-1), u_steps[k]]).to(d.device)
                xs.append(d.directional(z)[0].reshape(self.state_shape).cpu())
        return torch.stack(xs)

    def rollout(self, x0, u_steps):
        with torch.no_grad():
            return self._rollout(
                torch.as_tensor(np.asarray(x0, dtype=float)),
                torch.as_tensor(np.asarray(u_steps, dtype=float)),
            ).numpy()

    def _forward_sensitivities(self, states, u, moves):
        """d x_k / d (move j) in forward mode, step k applying move min(k, moves - 1): step k carries
        the directions of the moves applied so far (causality: x_k depends on no later one), at the
        rollout's states; at most n_u M directions a step, against n_x + n_u per step for every
        step's full Jacobian chained."""
        d, steps, m = self.derivatives, len(u), u.shape[1]
        n = int(np.prod(self.state_shape))
        jac = np.zeros((steps + 1, n, moves, m))
        x_all = states.reshape(steps + 1, n).to(d.device)
        u = u.to(d.device)
        tangents = torch.zeros((0, n), dtype=torch.float64, device=d.device)
        eye = torch.eye(m, dtype=torch.float64, device=d.device)
        for k in range(steps):
            move = min(k, moves - 1)
            directions = torch.zeros(((move + 1) * m, n + m), dtype=torch.float64, device=d.device)
            directions[: len(tangents), :n] = tangents  # a new move's directions start at zero in x
            directions[move * m :, n:] = eye
            _, tangents = d.directional(torch.cat([x_all[k], u[k]]), directions)
            jac[k + 1, :, : move + 1] = tangents.reshape(move + 1, m, n).permute(2, 0, 1).cpu().numpy()
        return states.numpy(), jac.reshape(steps + 1, *self.state_shape, moves, m)

    def _states(self, x0, u, states):
        if states is None:
            with torch.no_grad():
                return self._rollout(torch.as_tensor(np.asarray(x0, dtype=float)), u)
        return torch.as_tensor(np.asarray(states, dtype=float))

    def move_jacobian(self, x0, u_steps, moves, states=None):
        if self.derivatives is None:
            return super().move_jacobian(x0, u_steps, moves, states)
        u = torch.as_tensor(np.asarray(u_steps, dtype=float))
        return self._forward_sensitivities(self._states(x0, u, states), u, moves)

    def rollout_jacobian(self, x0, u_steps, states=None):
        """The rollout (unless given), then its sensitivities: forward along the inputs where the
        network is structured, else every step's d x_{k+1}/d x_k and d x_{k+1}/d u_k in one reverse
        pass per state over all P steps at once (rows are independent, so the Jacobian of the rows' sum
        is each row's), chained: n_states backward passes, against one per entry of the rollout before."""
        u = torch.as_tensor(np.asarray(u_steps, dtype=float))
        states = self._states(x0, u, states)
        steps, n = len(u), int(np.prod(self.state_shape))
        if self.derivatives is not None:  # every applied input its own move
            return self._forward_sensitivities(states, u, steps)
        a, b = jacrev(lambda x, v: self.network(x, v).sum(0), argnums=(0, 1))(states[:-1], u)
        # a: (*shape, P, *shape); b: (*shape, P, m)
        a = a.reshape(n, steps, n).permute(1, 0, 2).numpy()
        b = b.reshape(n, steps, -1).permute(1, 0, 2).numpy()
        return states.numpy(), chained_sensitivities(a, b, self.state_shape)
