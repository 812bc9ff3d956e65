"""The physics-informed objective (no data): the plant's backward-Euler residual at the network's output,
and the states and inputs it is evaluated at.

The residual of `Plant.step_residual` has units of field per time. Multiplied by Δt it becomes a
change of state over one step, and divided by the field's range (from `plant.state_bounds()`) it
becomes comparable across fields: for Benchmark 2 an error of 1 K and one of 0.085 mol/L weigh the
same (both 5 % of their range). The loss is the mean of its squares over samples, fields and nodes.
"""

from __future__ import annotations

import numpy as np


class PhysicsLoss:
    """mean((Δt / range) * step_residual(NN(x, u), x, u))^2 for one plant, on one dtype and device."""

    def __init__(self, plant, dtype=None, device="cpu"):
        import torch

        self.plant = plant
        lo, hi = plant.state_bounds()
        scale = plant.config.dt / (np.asarray(hi) - np.asarray(lo))
        self.scale = torch.as_tensor(scale, dtype=dtype or torch.float64, device=device)

    def normalized_residual(self, x_next, x, u):
        return self.plant.step_residual(x_next, x, u) * self.scale

    def __call__(self, step, x, u):
        return self.normalized_residual(step(x, u), x, u).square().mean()


def uniform_samples(plant, n: int, generator, dtype=None, device="cpu"):
    """n states uniform over the state box (every node independently) and n inputs over the input box."""
    import torch

    dtype = dtype or torch.float64
    bounds = [*plant.state_bounds(), *plant.input_bounds()]
    x_lo, x_hi, u_lo, u_hi = (torch.as_tensor(b, dtype=dtype) for b in bounds)
    x = x_lo + (x_hi - x_lo) * torch.rand((n, *plant.state_shape), generator=generator, dtype=dtype)
    u = u_lo + (u_hi - u_lo) * torch.rand((n, plant.n_inputs), generator=generator, dtype=dtype)
    return x.to(device), u.to(device)


def level_mix_samples(plant, n: int, generator, dtype=None, device="cpu"):
    """Uniform samples pulled towards flat profiles: per field, level + r (uniform - level), level and r in U(0, 1).

    Uniform sampling never visits flat profiles (all ten nodes near 0.15 has probability ~1e-9),
    yet reactors mostly have smooth profiles, near such diagonals of the box; r = 1 is the uniform
    sample, r = 0 a flat one. Every sample stays inside the box (a convex combination of two points
    of it); the inputs stay uniform.
    """
    import torch

    x, u = uniform_samples(plant, n, generator, dtype)
    dtype = x.dtype
    lo, hi = (torch.as_tensor(b, dtype=dtype) for b in plant.state_bounds())
    n_fields = plant.state_shape[0]
    level = torch.rand((n, n_fields, 1), generator=generator, dtype=dtype)
    amplitude = torch.rand((n, n_fields, 1), generator=generator, dtype=dtype)
    unit = (x - lo) / (hi - lo)
    x = lo + (hi - lo) * (level + amplitude * (unit - level))
    return x.to(device), u.to(device)


#: the sampling choices of `TrainingConfig.sampling`
SAMPLERS = {"uniform": uniform_samples, "level-mix": level_mix_samples}
