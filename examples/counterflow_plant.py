"""A counter-current double-pipe heat exchanger, the second worked example of `docs/writing-plugins.md`:
two fields flowing in opposite directions.

The hot side T_h flows toward higher z (its inlet, the input T_h_in, lies before node 0), the cold side T_c
toward lower z (its inlet, at the fixed `t_cold_in`, lies after the last node); heat passes from hot to cold
at every node. The controlled output is the cold outlet, at node 0. The defaults are small (10 nodes, 4
closed-loop steps) so that a closed loop takes seconds; `tests/test_flow_direction.py` runs this plant on
every transcriber.

Not an installed distribution: this module is a plugin module as it stands (it has the hook), so a script
registers it with `load_registry(extra_plugins=[counterflow_plant])`; a distribution of your own names it
in its entry point (`docs/writing-plugins.md`, sections 2-3).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from surrogate_nmpc.plant_api import (
    NUMPY_OPS,
    BackwardEulerPlant,
    PlantConfig,
    SteadyStartPlant,
    hookimpl,
    upwind_difference,
)


class ExchangerConfig(PlantConfig):
    # options that do not change the step: a trained surrogate stays valid when they change
    CONTROLLER_FIELDS = PlantConfig.CONTROLLER_FIELDS | {"u_initial", "setpoint_offset"}

    dt: float = Field(0.25, gt=0, description="s")
    prediction_horizon: int = Field(6, gt=0)
    control_horizon: int = Field(2, gt=0)
    n_steps: int = Field(4, gt=0)
    n_nodes: int = Field(10, ge=2)
    length: float = Field(1.0, gt=0, description="m")
    ua_hot: float = Field(1.0, gt=0, description="1/s")
    ua_cold: float = Field(1.0, gt=0, description="1/s")
    t_cold_in: float = Field(290.0, description="K")
    u_initial: tuple[float, float, float] = (1.0, 1.0, 350.0)
    setpoint_offset: float = Field(3.0, description="K, the cold outlet's setpoint above its initial value")


class CounterFlow(SteadyStartPlant, BackwardEulerPlant):
    """Starts at the steady state under `u_initial` (`SteadyStartPlant`); the real process is the plant's own
    backward-Euler step (`BackwardEulerPlant`)."""

    NAME = "hx-counterflow"
    DESCRIPTION = "counter-current double-pipe heat exchanger (worked example)"
    Config = ExchangerConfig
    FIELDS = ("T_h", "T_c")
    INPUTS = ("v_hot", "v_cold", "T_h_in")
    OUTPUTS = ("T_c_out",)
    UNITS = {"T_h": "K", "T_c": "K", "v_hot": "m/s", "v_cold": "m/s", "T_h_in": "K", "T_c_out": "K", "t": "s"}
    OUTPUT_NODES = ((1, 0),)  # (field T_c, node 0): where the cold side leaves

    config: ExchangerConfig

    @property
    def grid_spacing(self):
        return self.config.length / self.config.n_nodes

    def cold_convection(self, t_c, ops):
        return upwind_difference(t_c, self.config.t_cold_in, self.grid_spacing, ops, direction=-1)

    def rhs(self, x, u, ops):
        c, dz = self.config, self.grid_spacing
        t_h, t_c = x[..., 0, :], x[..., 1, :]
        v_h, v_c, t_h_in = u[..., 0:1], u[..., 1:2], u[..., 2:3]
        exchange = t_h - t_c
        return ops.stack(
            [
                -v_h * upwind_difference(t_h, t_h_in, dz, ops) - c.ua_hot * exchange,
                -v_c * self.cold_convection(t_c, ops) + c.ua_cold * exchange,
            ]
        )

    def steady_state(self, u):
        """rhs(x, u) = 0: rhs is linear in the state, so one linear solve."""
        shape = self.state_shape
        offset = self.rhs(np.zeros(shape), u, NUMPY_OPS).ravel()
        columns = [self.rhs(e.reshape(shape), u, NUMPY_OPS).ravel() - offset for e in np.eye(self.n_states)]
        return np.linalg.solve(np.array(columns).T, -offset).reshape(shape)

    def state_bounds(self):
        return np.full(self.state_shape, 270.0), np.full(self.state_shape, 400.0)

    def input_bounds(self):
        return np.array([0.5, 0.5, 330.0]), np.array([2.0, 2.0, 380.0])

    def setpoint(self, k):
        return np.array([self.initial_state()[1, 0] + self.config.setpoint_offset])

    def output_weights(self):
        return np.array([1.0])

    def input_move_weights(self):
        return np.array([1.0, 1.0, 1e-2])


@hookimpl
def surrogate_nmpc_register_plants():
    return [CounterFlow]
