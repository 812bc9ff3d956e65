"""What the built-in plants share: equations held by a `physics` object on `config.n_nodes` uniform
nodes, the input applied before the first step in `config.u_initial`, and (for the plants that
start at rest) a steady initial state that must lie inside the state bounds."""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from ..errors import PlantSimulationError
from ..interfaces.plant import Plant


class GridPhysicsPlant(Plant):
    """A plant whose `physics` (a dataclass of `physics/`, with `dz` and `rhs`) is its model."""

    physics: object

    @property
    def n_nodes(self):
        return self.config.n_nodes

    @property
    def grid_spacing(self):
        return self.physics.dz

    def rhs(self, x, u, ops):
        return self.physics.rhs(x, u, ops)

    def initial_input(self):
        return np.array(self.config.u_initial, dtype=float)


class SteadyStartPlant(GridPhysicsPlant):
    """Starts at the steady state under the initial input (`steady_state(u)`), computed once."""

    _initial_state: np.ndarray | None = None

    @abstractmethod
    def steady_state(self, u) -> np.ndarray:
        """The state at which rhs(x, u) = 0."""

    def initial_state(self):
        if self._initial_state is None:
            x = self.steady_state(self.initial_input())
            lo, hi = self.state_bounds()
            if np.any(x < lo) or np.any(x > hi):
                raise PlantSimulationError(
                    f"plant {self.NAME}: the steady state at the initial input {list(self.config.u_initial)} "
                    "lies outside the state bounds"
                )
            self._initial_state = x
        return self._initial_state.copy()
