"""A horizon surrogate as the rollout of single shooting and the condensed transcription: one network
call gives x_1 .. x_P, and forward-mode AD along the M n_u moves gives their sensitivities (the
network's inputs are only x_0 and the moves). Import only inside methods (torch)."""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ConfigError
from ..interfaces.embedding import RolloutModel


class HorizonRollout(RolloutModel):
    def __init__(self, network):
        self.network = network.requires_grad_(False)
        self.moves = network.control_horizon

    def _moves(self, u_steps) -> torch.Tensor:
        u = np.asarray(u_steps, dtype=float)
        if len(u) != self.network.prediction_horizon or not np.array_equal(
            u[self.moves :], np.broadcast_to(u[self.moves - 1], u[self.moves :].shape)
        ):
            raise ConfigError(
                f"a horizon model predicts {self.network.prediction_horizon} steps under {self.moves} moves "
                "held after the last: these inputs are not of that form"
            )
        return torch.as_tensor(u[: self.moves])

    def _states(self, x0, moves):
        x0 = torch.as_tensor(np.asarray(x0, dtype=float))[None]
        return torch.cat([x0, self.network(x0, moves[None])[0]])

    def rollout(self, x0, u_steps):
        with torch.no_grad():
            return self._states(x0, self._moves(u_steps)).numpy()

    def move_jacobian(self, x0, u_steps, moves, states=None):
        if moves != self.moves:
            raise ConfigError(f"this horizon model takes {self.moves} moves, not {moves}")
        v = self._moves(u_steps)

        def states_twice(m):
            states = self._states(x0, m)
            return states, states

        jac, states = torch.func.jacfwd(states_twice, has_aux=True)(v)
        return states.numpy(), jac.numpy()  # (P+1, fields, nodes, moves, n_inputs)

    def rollout_jacobian(self, x0, u_steps, states=None):
        raise ConfigError(
            "a horizon model's derivatives are by move (its inputs are the moves, not every step's input)"
        )
