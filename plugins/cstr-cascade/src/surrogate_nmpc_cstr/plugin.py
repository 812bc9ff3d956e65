"""Tanks in series, first-order reaction: dC_i/dt = F/V (C_{i-1} - C_i) - k C_i, C_0 = C_in.

The physics is one array function (`rhs`), so the library's NLP backends, simulator and training
loss all use it unchanged; the plant inherits RK45 simulation from `MethodOfLinesPlant`.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from surrogate_nmpc.plant_api import (
    MethodOfLinesPlant,
    PlantConfig,
    hookimpl,
    setpoint_schedule,
    upwind_difference,
)


class CascadeConfig(PlantConfig):
    # options that do not change the step: a trained surrogate stays valid when they change
    CONTROLLER_FIELDS = PlantConfig.CONTROLLER_FIELDS | {
        *("c_bounds", "c_in_bounds", "flow_bounds", "u_initial", "c_out_setpoint", "setpoint_changes"),
        *("weight_c_out", "weight_c_in", "weight_flow"),
    }

    dt: float = Field(0.5, gt=0, description="min")
    prediction_horizon: int = Field(20, gt=0)
    control_horizon: int = Field(5, gt=0)
    n_steps: int = Field(40, gt=0)
    n_tanks: int = Field(5, ge=1)
    tank_volume: float = Field(1.0, gt=0, description="L")
    k: float = Field(0.5, ge=0, description="1/min")
    c_bounds: tuple[float, float] = (0.0, 2.0)
    c_in_bounds: tuple[float, float] = (0.0, 2.0)
    flow_bounds: tuple[float, float] = (0.1, 3.0)
    u_initial: tuple[float, float] = (1.0, 1.0)
    c_out_setpoint: float = 0.5
    setpoint_changes: list[tuple[int, float]] = [(20, 0.7)]
    weight_c_out: float = 10.0
    weight_c_in: float = 0.1
    weight_flow: float = 0.1


class CSTRCascade(MethodOfLinesPlant):
    NAME = "cstr-cascade"
    DESCRIPTION = "stirred tanks in series with a first-order reaction (plugin example)"
    Config = CascadeConfig
    FIELDS = ("C",)
    INPUTS = ("C_in", "F")
    OUTPUTS = ("C_out",)
    OUTPUT_NODES = ((0, -1),)  # the last tank
    UNITS = {"C": "mol/L", "C_in": "mol/L", "F": "L/min", "C_out": "mol/L", "t": "min"}

    config: CascadeConfig

    @property
    def n_nodes(self):
        return self.config.n_tanks

    @property
    def grid_spacing(self):
        return self.config.tank_volume

    def rhs(self, x, u, ops):
        c = x[..., 0, :]
        c_in, flow = u[..., 0:1], u[..., 1:2]
        return ops.stack(
            [-flow * upwind_difference(c, c_in, self.config.tank_volume, ops) - self.config.k * c]
        )

    def state_bounds(self):
        lo, hi = self.config.c_bounds
        return np.full(self.state_shape, lo), np.full(self.state_shape, hi)

    def input_bounds(self):
        c = self.config
        return np.array([c.c_in_bounds[0], c.flow_bounds[0]]), np.array([c.c_in_bounds[1], c.flow_bounds[1]])

    def initial_state(self):
        """Steady state under the initial input: C_i = C_in (F/V / (F/V + k))^i."""
        c_in, flow = self.config.u_initial
        ratio = (flow / self.config.tank_volume) / (flow / self.config.tank_volume + self.config.k)
        return (c_in * ratio ** np.arange(1, self.n_nodes + 1))[None, :]

    def initial_input(self):
        return np.array(self.config.u_initial, dtype=float)

    def setpoint(self, k):
        c = self.config
        return np.array([setpoint_schedule(k, c.setpoint_changes, c.c_out_setpoint)])

    def output_weights(self):
        return np.array([self.config.weight_c_out])

    def input_move_weights(self):
        return np.array([self.config.weight_c_in, self.config.weight_flow])


@hookimpl
def surrogate_nmpc_register_plants():
    return [CSTRCascade]
