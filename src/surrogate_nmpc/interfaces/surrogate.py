"""Surrogate: a trained network standing in for one sampling step, (x_k, u_k) -> x_{k+1}."""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from .component import Component


class Surrogate(Component):
    """A one-step model of a plant. `bind` loads or checks the trained weights for that plant."""

    PROVIDES = frozenset({"surrogate"})

    @abstractmethod
    def bind(self, plant) -> None:
        """Load the trained model for `plant`; refuse one whose fields, nodes or inputs do not match."""

    @abstractmethod
    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} for states shaped (..., n_fields, n_nodes) and inputs shaped (..., n_inputs)."""

    def bound_model(self) -> dict:
        """What identifies the trained model `bind` loaded (e.g. its file and the SHA-256 of its weights),
        recorded in the run's resolved configuration so that a run is never resumed on other weights."""
        return {}
