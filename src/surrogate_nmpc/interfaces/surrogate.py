"""Surrogate: a trained network standing in for one sampling step, (x_k, u_k) -> x_{k+1}."""

from __future__ import annotations

from abc import abstractmethod

import numpy as np
from pydantic import Field

from .component import Availability, Component, ComponentConfig


class NetworkSurrogateConfig(ComponentConfig):
    """What every network surrogate takes, built-in or read from a file: one default for the thread count,
    set where the process sets its threads (`assembly.assemble`, the surrogate commands)."""

    torch_threads: int | None = Field(
        1,
        ge=1,
        description="torch intra-op threads while the controller runs; these networks are small, so one "
        "thread is fastest, and more threads collapse when another process shares the cores (None: torch's default)",
    )


class Surrogate(Component):
    """A one-step model of a plant. `bind` loads or checks the trained weights for that plant."""

    PROVIDES = frozenset({"surrogate"})

    @abstractmethod
    def bind(self, plant) -> None:
        """Load the trained model for `plant`; refuse one whose fields, nodes or inputs do not match."""

    @abstractmethod
    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} for states shaped (..., n_fields, n_nodes) and inputs shaped (..., n_inputs)."""

    @classmethod
    def model_for(cls, plant_cls: type) -> Availability:
        """Whether this surrogate has a model for plants of `plant_cls` without options (a shipped
        model); if not, why and what to do. `list-plugins --combinations` shows it."""
        return Availability(True)

    def misfit(self, plant) -> str:
        """Why the trained model these options name was not made for this configuration of `plant`
        (another grid, other physics), in one line; '' when it was, or when `bind` would fail for
        another reason (it says why). A bench records a misfit case as not applicable, unrun."""
        return ""

    def bind_record(self) -> dict:
        """What `bind` measured of the model that `summary.json["network"]["bind"]` records (the one-step
        check against the plant); {} when it measures nothing."""
        return {}

    def bound_model(self) -> dict:
        """What identifies the trained model `bind` loaded (e.g. its file and the SHA-256 of its weights),
        recorded in the run's resolved configuration so that a run is never resumed on other weights."""
        return {}


def batched(name: str, x, u, state_shape, n_inputs: int):
    """States and inputs with any matching leading batch dimensions as (B, *state_shape) and
    (B, n_inputs) float arrays, and that batch shape; a one-line error when they do not fit."""
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    state_shape = tuple(state_shape)
    if x.shape[-2:] != state_shape or u.shape[-1:] != (n_inputs,):
        raise ValueError(
            f"{name}: states must end in {state_shape} and inputs in ({n_inputs},), got {x.shape} and {u.shape}"
        )
    batch = np.broadcast_shapes(x.shape[:-2], u.shape[:-1])
    x = np.broadcast_to(x, batch + state_shape).reshape(-1, *state_shape)
    u = np.broadcast_to(u, batch + (n_inputs,)).reshape(-1, n_inputs)
    return x, u, batch
