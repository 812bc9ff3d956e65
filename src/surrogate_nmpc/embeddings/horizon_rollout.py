"""A horizon surrogate as the rollout of single shooting and the condensed transcription: one network
call gives x_1 .. x_P, and the same pass carrying the M n_u move directions gives their
sensitivities (the network's inputs are only x_0 and the moves; `HorizonNetwork.move_jacobian`).
Import only inside methods (torch)."""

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
        x0 = torch.as_tensor(np.asarray(x0, dtype=float))
        states, jac = self.network.move_jacobian(x0, self._moves(u_steps))
        start = torch.zeros((1, *jac.shape[1:]), dtype=jac.dtype)  # x_0 depends on no move
        return torch.cat([x0[None], states]).numpy(), torch.cat([start, jac]).numpy()

    def rollout_jacobian(self, x0, u_steps, states=None):
        raise ConfigError(
            "a horizon model's derivatives are by move (its inputs are the moves, not every step's input)"
        )
