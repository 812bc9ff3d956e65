"""The physics-informed objective (no data): the plant's backward-Euler residual at the network's output,
and the states and inputs it is evaluated at.

The residual of `Plant.step_residual` has units of accumulated quantity per time. Multiplied by Δt
it becomes a change of that quantity over one step, and divided by the quantity's range over the
state box it becomes comparable across fields: for Benchmark 2 an error of 1 K and one of
0.085 mol/L weigh the same (both 5 % of their range). Where the accumulated quantity is the state
itself (Benchmarks 1, 2) that range is the state box; otherwise (Benchmark 3 accumulates
concentrations of flow states) it is measured on samples of the box. The loss is the mean of the
squares over samples, fields and nodes.

The residual is evaluated at the network's output projected onto the plant's `state_domain` (where
its physics is defined: Benchmark 3's rates take fractional powers of partial pressures, so its
flows must stay positive), and the squared distance of the output from that domain, normalized
like a state error, is added. Outputs inside the domain — always, for Benchmarks 1 and 2, whose
domain is unbounded — see exactly the plain residual loss.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field, field_validator

from ..errors import ConfigError

#: samples of the box used to measure the range of a non-trivial accumulated quantity
RANGE_SAMPLES = 4096


class PhysicsLoss:
    """mean(((Δt / range) * step_residual(P(NN(x, u)), x, u))^2 + ((NN - P(NN)) / box)^2), P the
    projection onto the plant's state domain, for one plant, on one dtype and device."""

    def __init__(self, plant, dtype=None, device="cpu"):
        import torch

        from ..interfaces.plant import Plant
        from ..physics.ops import ops_for

        dtype = dtype or torch.float64
        self.plant = plant
        lo, hi = (torch.as_tensor(np.asarray(b), dtype=dtype, device=device) for b in plant.state_bounds())
        self.box = hi - lo
        self.domain = [
            torch.as_tensor(np.broadcast_to(b, plant.state_shape).copy(), dtype=dtype, device=device)
            for b in plant.state_domain()
        ]
        if type(plant).accumulation is Plant.accumulation:
            spread = self.box
        else:
            x, u = uniform_samples(plant, RANGE_SAMPLES, torch.Generator().manual_seed(0), dtype)
            accumulated = plant.accumulation(x, u, ops_for(x)).to(device)
            spread = accumulated.amax(dim=0) - accumulated.amin(dim=0)
        self.scale = plant.config.dt / spread

    def normalized_residual(self, x_next, x, u):
        return self.plant.step_residual(x_next, x, u) * self.scale

    def __call__(self, step, x, u):
        return self.of_prediction(step(x, u), x, u)

    def of_prediction(self, predicted, x, u):
        """The loss of predicted next states of (x, u), a batch of steps."""
        import torch

        inside = torch.minimum(torch.maximum(predicted, self.domain[0]), self.domain[1])
        outside = (predicted - inside) / self.box
        return (self.normalized_residual(inside, x, u).square() + outside.square()).mean()


class HorizonLoss:
    """The physics loss of every step of a predicted horizon: the network's states x_1 .. x_P from x_0
    and the moves (held after M) must satisfy the plant's backward-Euler residual step by step, each
    step between two predicted states (the first from x_0), so the whole trajectory is trained."""

    def __init__(self, plant, prediction_horizon: int, dtype=None, device="cpu"):
        self.physics = PhysicsLoss(plant, dtype, device)
        self.prediction_horizon = prediction_horizon

    def __call__(self, network, x0, moves):
        import torch

        predicted = network(x0, moves)  # (B, P, fields, nodes)
        previous = torch.cat([x0[:, None], predicted[:, :-1]], dim=1)
        held = moves[:, -1:].expand(-1, self.prediction_horizon - moves.shape[1], -1)
        inputs = torch.cat([moves, held], dim=1)
        return self.physics.of_prediction(
            predicted.flatten(0, 1), previous.flatten(0, 1), inputs.flatten(0, 1)
        )


def loss_for(architecture, plant, dtype=None, device="cpu"):
    """The training loss of an architecture: one step's (`PhysicsLoss`) or the horizon's (`HorizonLoss`)."""
    if architecture.kind == "horizon-fnn":
        return HorizonLoss(plant, architecture.prediction_horizon, dtype, device)
    return PhysicsLoss(plant, dtype, device)


def plant_box(plant) -> tuple:
    """(x_lo, x_hi, u_lo, u_hi): the plant's state and input bounds, the default sampling box."""
    return (*plant.state_bounds(), *plant.input_bounds())


class SamplingRanges(BaseModel):
    """Intervals that replace a state field's (every node) or an input's bounds in the sampling box:
    where training samples, and validation draws its one-step samples."""

    state_ranges: dict[str, tuple[float, float]] = Field(
        default_factory=dict,
        description="field -> (low, high): sample every node of that field there instead of over its state bounds",
    )
    input_ranges: dict[str, tuple[float, float]] = Field(
        default_factory=dict,
        description="input -> (low, high): sample that input there instead of over its bounds",
    )

    @field_validator("state_ranges", "input_ranges")
    @classmethod
    def _ordered(cls, ranges):
        for name, (lo, hi) in ranges.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{name}: the range needs finite low < high (got {lo!r}, {hi!r})")
        return ranges

    def box(self, plant) -> tuple:
        """(x_lo, x_hi, u_lo, u_hi): the plant's bounds with these ranges in place; a name the plant
        lacks is a ConfigError."""
        x_lo, x_hi, u_lo, u_hi = (np.array(b, dtype=float) for b in plant_box(plant))
        for names, ranges, lo, hi, what in (
            (plant.FIELDS, self.state_ranges, x_lo, x_hi, "state field"),
            (plant.INPUTS, self.input_ranges, u_lo, u_hi, "input"),
        ):
            for name, (low, high) in ranges.items():
                if name not in names:
                    raise ConfigError(
                        f"sampling range for {name!r}: plant {plant.NAME!r} has no {what} of that name "
                        f"(its {what}s: {', '.join(names)})"
                    )
                lo[names.index(name)], hi[names.index(name)] = low, high
        return x_lo, x_hi, u_lo, u_hi


def uniform_samples(plant, n: int, generator, dtype=None, device="cpu", box=None):
    """n states uniform over the state box (every node independently) and n inputs over the input box
    (`box`, (x_lo, x_hi, u_lo, u_hi), in place of the plant's bounds where given)."""
    import torch

    dtype = dtype or torch.float64
    bounds = plant_box(plant) if box is None else box
    x_lo, x_hi = (torch.as_tensor(b, dtype=dtype) for b in bounds[:2])
    x = x_lo + (x_hi - x_lo) * torch.rand((n, *plant.state_shape), generator=generator, dtype=dtype)
    return x.to(device), uniform_inputs(plant, (n,), generator, dtype, device, bounds)


def uniform_inputs(plant, shape: tuple[int, ...], generator, dtype=None, device="cpu", box=None):
    """Inputs (*shape, n_inputs) uniform over the input box (of `box` where given)."""
    import torch

    dtype = dtype or torch.float64
    bounds = plant_box(plant) if box is None else box
    u_lo, u_hi = (torch.as_tensor(b, dtype=dtype) for b in bounds[2:])
    u = u_lo + (u_hi - u_lo) * torch.rand((*shape, plant.n_inputs), generator=generator, dtype=dtype)
    return u.to(device)


def level_mix_samples(plant, n: int, generator, dtype=None, device="cpu", box=None):
    """Uniform samples pulled towards flat profiles: per field, level + r (uniform - level), level and r in U(0, 1).

    Uniform sampling never visits flat profiles (all ten nodes near 0.15 has probability ~1e-9),
    yet reactors mostly have smooth profiles, near such diagonals of the box; r = 1 is the uniform
    sample, r = 0 a flat one. Every sample stays inside the box (a convex combination of two points
    of it); the inputs stay uniform.
    """
    import torch

    box = plant_box(plant) if box is None else box
    x, u = uniform_samples(plant, n, generator, dtype, box=box)
    dtype = x.dtype
    lo, hi = (torch.as_tensor(b, dtype=dtype) for b in box[:2])
    n_fields = plant.state_shape[0]
    level = torch.rand((n, n_fields, 1), generator=generator, dtype=dtype)
    amplitude = torch.rand((n, n_fields, 1), generator=generator, dtype=dtype)
    unit = (x - lo) / (hi - lo)
    x = lo + (hi - lo) * (level + amplitude * (unit - level))
    return x.to(device), u.to(device)


#: the sampling choices of `TrainingConfig.sampling`
SAMPLERS = {"uniform": uniform_samples, "level-mix": level_mix_samples}
