"""A network's one-step prediction against the plant's own step, at bind.

A network read in the wrong layout (trained on [u | x], bound as [x | u]), in other units, or with
its residual counted twice reads cleanly and agrees with itself, then drives the loop to the wrong
place. The plant is at hand: its backward-Euler step (`Plant.predict_step`, the transcription's own)
at random points of the training box says how far the network is from it, per field, as the RMS
over points and nodes relative to the field's range.
"""

from __future__ import annotations

import numpy as np

#: random points of the training box the network is compared with the plant at
PLANT_CHECK_POINTS = 32


def plant_points(plant, n: int = PLANT_CHECK_POINTS, seed: int = 0):
    """(x, u, the plant's own x_{k+1}) at `n` random points of its box."""
    rng = np.random.default_rng(seed)
    x_lo, x_hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    x = rng.uniform(x_lo, x_hi, (n, *plant.state_shape))
    u = rng.uniform(u_lo, u_hi, (n, plant.n_inputs))
    return x, u, np.stack([plant.predict_step(xi, ui) for xi, ui in zip(x, u)])


def field_errors(predicted: np.ndarray, expected: np.ndarray, plant) -> dict[str, float]:
    """Per field: the RMS of predicted - expected over points and nodes, relative to the field's range
    (the widest node's, where the bounds differ between nodes)."""
    x_lo, x_hi = (np.asarray(b, dtype=float) for b in plant.state_bounds())
    span = (x_hi - x_lo).max(axis=-1)
    relative = (predicted - expected) / span[None, :, None]
    return {field: float(np.sqrt(np.mean(relative[:, i] ** 2))) for i, field in enumerate(plant.FIELDS)}


def describe_errors(errors: dict[str, float]) -> str:
    return ", ".join(f"{field} {error:.3g}" for field, error in errors.items())
