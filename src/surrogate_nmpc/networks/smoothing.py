"""Kinked networks (ReLU and its family) made twice differentiable for an interior-point solver.

Ipopt's convergence theory, and in practice its convergence on an NMPC horizon, needs twice
differentiable constraints; max(z, 0) has a jump in its slope that its Newton steps keep crossing
(a ReLU network hits the iteration limit at every step of Benchmark 1). `smoothed` replaces each
kinked activation's max(z, 0) by log(1 + exp(s z)) / s (`Activation.smoothed`), and the two numbers
that say how far that moved the network, both relative to each state's range:
- `smoothing_bound`: a bound that holds everywhere, from each activation's largest change and slope
  propagated through the layers' absolute weights (loose: every neuron at its worst at once);
- `smoothing_gap`: the largest difference measured at random points of the training box.
`choose_sharpness` takes the least sharp s of a ladder whose measured difference is within a
tolerance: the smoothest problem that is still the user's network to that tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .description import NetworkDescription

#: the sharpness values tried, least sharp first (s: max(z, 0) is at most log(2)/s away)
SHARPNESS_LADDER = tuple(float(f * 10**e) for e in range(0, 6) for f in (1, 2, 5))
#: random points of the training box the difference is measured at
GAP_POINTS = 2000


def is_kinked(description: NetworkDescription) -> bool:
    """Whether a layer uses an exact kinked activation (relu, leaky_relu, elu, selu, hardtanh)."""
    return any(layer.activation is not None and not layer.activation.smooth for layer in description.layers)


def smoothed(description: NetworkDescription, sharpness: float) -> NetworkDescription:
    """The network with every kinked activation's max(z, 0) replaced by log(1 + exp(s z)) / s."""
    layers = tuple(
        layer if layer.activation is None else replace(layer, activation=layer.activation.smoothed(sharpness))
        for layer in description.layers
    )
    return replace(description, layers=layers)


def smoothing_bound(description: NetworkDescription, sharpness: float) -> np.ndarray:
    """Per state (n_fields, n_nodes): a bound on |smoothed - exact| of x_{k+1} anywhere, relative to
    the state's range. Layer by layer, e <- slope(act) |W| e + change(act) on the scaled values; the
    output's scaled units are half the state's range."""
    net = description.dense_equivalent()
    if any(layer.norm is not None for layer in net.layers):  # no useful Lipschitz bound through one
        return np.full(description.state_shape, np.inf)
    error = np.zeros(net.layers[0].weight.shape[1])
    for layer in net.layers:
        spread = np.abs(layer.weight) @ error
        if layer.activation is None:
            error = spread
        else:
            smooth = layer.activation.smoothed(sharpness)
            error = smooth.lipschitz * spread + smooth.smoothing_gap
    return (error / 2).reshape(description.state_shape)


def _box_points(description: NetworkDescription, n: int, seed: int):
    s = description.scaling
    rng = np.random.default_rng(seed)
    n_fields, n_nodes = description.state_shape
    x = rng.uniform(s.x_lo, s.x_hi, (n, n_fields, n_nodes))
    u = rng.uniform(s.u_lo, s.u_hi, (n, description.n_inputs))
    return x, u


def smoothing_gap(
    description: NetworkDescription, sharpness: float, n: int = GAP_POINTS, seed: int = 0
) -> np.ndarray:
    """Per state: the largest |smoothed - exact| of x_{k+1} at `n` random points of the training box,
    relative to the state's range."""
    x, u = _box_points(description, n, seed)
    s = description.scaling
    gap = np.abs(smoothed(description, sharpness).evaluate(x, u) - description.evaluate(x, u)).max(axis=0)
    return gap / (s.x_hi - s.x_lo)


@dataclass(frozen=True)
class Smoothing:
    """What was done to a kinked network, as `summary.json` records it."""

    sharpness: float
    #: the largest measured difference at random points of the training box, relative to the range
    measured_gap: float
    #: the bound that holds everywhere, relative to the range
    bound: float
    #: the tolerance the sharpness was chosen for (None: the user set the sharpness)
    tolerance: float | None

    def as_dict(self) -> dict:
        return {
            "kinks": "smooth",
            "sharpness": self.sharpness,
            "measured_gap": self.measured_gap,
            "bound": self.bound,
            "tolerance": self.tolerance,
            "points": GAP_POINTS,
        }


def measure(description: NetworkDescription, sharpness: float, tolerance: float | None = None) -> Smoothing:
    return Smoothing(
        sharpness,
        float(smoothing_gap(description, sharpness).max()),
        float(smoothing_bound(description, sharpness).max()),
        tolerance,
    )


def choose_sharpness(description: NetworkDescription, tolerance: float) -> Smoothing:
    """The least sharp s of `SHARPNESS_LADDER` whose measured difference is within `tolerance` (relative
    to each state's range); the sharpest one if none is (its measured gap then says by how much)."""
    for sharpness in SHARPNESS_LADDER:
        found = measure(description, sharpness, tolerance)
        if found.measured_gap <= tolerance:
            return found
    return found
