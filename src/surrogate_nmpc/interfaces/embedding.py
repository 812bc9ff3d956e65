"""Embedding: how the one-step model (PDE or surrogate) enters the optimization problem."""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from .component import Component


class Embedding(Component):
    KIND = "embedding"

    @abstractmethod
    def add_step_model(self, builder, plant, surrogate, x_next, x, u) -> None:
        """Constrain x_next[k] to follow (x[k], u[k]) for every step k.

        `x_next` and `x` are object arrays shaped (P, n_fields, n_nodes) of the builder's variables,
        `u` is shaped (P, n_inputs) (inputs already held after the control horizon).
        """

    @abstractmethod
    def predict_step(self, plant, surrogate, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The same step model evaluated numerically, for initial guesses and warm starts."""
