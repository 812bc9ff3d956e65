"""Plug-flow reactors of Benchmarks 1 and 2: first-order upwind differences in space.

Each function returns the time derivative of the states at the nodes z_1..z_n (method of lines);
the inlet z_0 is a boundary value taken from the inputs. Backward Euler in time is applied by
`Plant.step_residual`, so the simulator, the training loss and the NLP share these lines.
"""

from __future__ import annotations

from dataclasses import dataclass

from .ops import ArrayOps
from .transport import upwind_difference

__all__ = ["IsothermalPFR", "NonIsothermalPFR", "upwind_difference"]


@dataclass(frozen=True)
class IsothermalPFR:
    """Benchmark 1: dC/dt = -F dC/dz - k C^2. States (C,); inputs (C_in, F)."""

    dz: float
    k: float

    def rhs(self, x, u, ops: ArrayOps):
        c = x[..., 0, :]
        c_in, flow = u[..., 0:1], u[..., 1:2]
        dcdt = -flow * upwind_difference(c, c_in, self.dz, ops) - self.k * c**2
        return ops.stack([dcdt])


@dataclass(frozen=True)
class NonIsothermalPFR:
    """Benchmark 2: butane isomerization PFR with heat exchange. States (C, T); inputs (C_in, F, T_a, T_in).

    dC/dt = -F dC/dz - k(T) C^2
    rho_cp dT/dt = -rho_cp F dT/dz + Ua (T_a - T) - dH k(T) C^2,   k(T) = k0 exp(-E_A / (R T))
    """

    dz: float
    rho_cp: float
    ua: float
    delta_h: float
    k0: float
    activation_energy: float
    gas_constant: float

    def rhs(self, x, u, ops: ArrayOps):
        c, temp = x[..., 0, :], x[..., 1, :]
        c_in, flow, t_a, t_in = u[..., 0:1], u[..., 1:2], u[..., 2:3], u[..., 3:4]
        rate = self.k0 * ops.exp(-self.activation_energy / (self.gas_constant * temp)) * c**2
        dcdt = -flow * upwind_difference(c, c_in, self.dz, ops) - rate
        dtdt = (
            -flow * upwind_difference(temp, t_in, self.dz, ops)
            + (self.ua * (t_a - temp) - self.delta_h * rate) / self.rho_cp
        )
        return ops.stack([dcdt, dtdt])
