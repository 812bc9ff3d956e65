"""Benchmarks 1 and 2 of the reference study: plug-flow reactors simulated by the method of lines.

The numbers are the reference study's, except where docs/benchmarks.md ("Modelling choices") says
otherwise; each one is a config field so users can vary them.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field
from scipy.optimize import fsolve

from ..errors import PlantSimulationError
from ..interfaces.plant import PlantConfig, setpoint_schedule
from ..physics.ops import NUMPY_OPS
from ..physics.pfr import IsothermalPFR, NonIsothermalPFR
from .grid import GridPhysicsPlant, SteadyStartPlant
from .simulation import MethodOfLinesPlant


class B1Config(PlantConfig):
    CONTROLLER_FIELDS = PlantConfig.CONTROLLER_FIELDS | {
        "c_bounds",
        "c_in_bounds",
        "flow_bounds",
        "c_initial",
        "u_initial",
        "c_out_setpoint",
        "setpoint_changes",
        "weight_c_out",
        "weight_c_in",
        "weight_flow",
    }

    dt: float = Field(0.1, gt=0)
    prediction_horizon: int = Field(40, gt=0)
    control_horizon: int = Field(10, gt=0)
    n_steps: int = Field(100, gt=0)
    n_nodes: int = Field(10, ge=2)
    length: float = Field(1.0, gt=0)
    k: float = Field(1.0, ge=0, description="second-order rate constant")
    c_bounds: tuple[float, float] = (0.1, 1.0)
    c_in_bounds: tuple[float, float] = (0.1, 1.0)
    flow_bounds: tuple[float, float] = (0.0, 1.0)
    c_initial: float = 0.5
    u_initial: tuple[float, float] = (0.5, 0.5)
    c_out_setpoint: float = 0.4
    setpoint_changes: list[tuple[int, float]] = [(50, 0.3)]
    weight_c_out: float = Field(1.0, ge=0)
    weight_c_in: float = Field(1.0, ge=0)
    weight_flow: float = Field(1.0, ge=0)


class IsothermalPFRPlant(GridPhysicsPlant, MethodOfLinesPlant):
    NAME = "b1"
    DESCRIPTION = "Benchmark 1: isothermal PFR, second-order reaction (C on n_nodes nodes, inputs C_in and F)"
    Config = B1Config
    FIELDS = ("C",)
    INPUTS = ("C_in", "F")
    OUTPUTS = ("C_out",)
    OUTPUT_NODES = ((0, -1),)  # the outlet
    UNITS = {"C": "mol/L", "C_in": "mol/L", "F": "1/time", "C_out": "mol/L", "t": "-"}

    config: B1Config

    def __init__(self, config=None):
        super().__init__(config)
        c = self.config
        self.physics = IsothermalPFR(dz=c.length / c.n_nodes, k=c.k)

    def state_bounds(self):
        lo, hi = self.config.c_bounds
        return np.full(self.state_shape, lo), np.full(self.state_shape, hi)

    def input_bounds(self):
        c = self.config
        return np.array([c.c_in_bounds[0], c.flow_bounds[0]]), np.array([c.c_in_bounds[1], c.flow_bounds[1]])

    def initial_state(self):
        return np.full(self.state_shape, self.config.c_initial)

    def setpoint(self, k):
        c = self.config
        return np.array([setpoint_schedule(k, c.setpoint_changes, c.c_out_setpoint)])

    def output_weights(self):
        return np.array([self.config.weight_c_out])

    def input_move_weights(self):
        return np.array([self.config.weight_c_in, self.config.weight_flow])


class B2Config(PlantConfig):
    CONTROLLER_FIELDS = PlantConfig.CONTROLLER_FIELDS | {
        *("c_bounds", "t_bounds", "c_in_bounds", "flow_bounds", "t_a_bounds", "t_in_bounds"),
        *("u_initial", "c_out_setpoint", "c_out_setpoint_changes", "t_out_setpoint"),
        *("t_out_setpoint_changes", "weight_c_out", "weight_t_out", "weight_c_in", "weight_flow"),
        *("weight_t_a", "weight_t_in"),
    }

    dt: float = Field(60.0, gt=0, description="s (our choice; the paper prints 0.1 s, see docs)")
    prediction_horizon: int = Field(40, gt=0)
    control_horizon: int = Field(10, gt=0)
    n_steps: int = Field(150, gt=0)
    n_nodes: int = Field(10, ge=2)
    volume: float = Field(5000.0, gt=0, description="L")
    rho_cp: float = 295.7
    ua: float = 1.389
    delta_h: float = -34.5
    k0: float = 4.79e7
    activation_energy: float = 65730.0
    gas_constant: float = 8.314
    c_bounds: tuple[float, float] = (0.2, 1.9)
    t_bounds: tuple[float, float] = (300.0, 320.0)
    c_in_bounds: tuple[float, float] = (0.2, 1.9)
    flow_bounds: tuple[float, float] = (1.062, 4.249)
    t_a_bounds: tuple[float, float] = (300.0, 320.0)
    t_in_bounds: tuple[float, float] = (300.0, 320.0)
    u_initial: tuple[float, float, float, float] = (1.0, 2.2, 315.0, 305.0)
    c_out_setpoint: float = 0.570
    c_out_setpoint_changes: list[tuple[int, float]] = [(100, 0.760)]
    t_out_setpoint: float = 315.0
    t_out_setpoint_changes: list[tuple[int, float]] = [(50, 312.0)]
    weight_c_out: float = 1 / 1.9**2
    weight_t_out: float = 1 / 20.0**2
    weight_c_in: float = 1 / 1.9**2
    weight_flow: float = 1 / 4.39**2
    weight_t_a: float = 1 / 20.0**2
    weight_t_in: float = 1 / 20.0**2


class NonIsothermalPFRPlant(SteadyStartPlant, MethodOfLinesPlant):
    NAME = "b2"
    DESCRIPTION = (
        "Benchmark 2: non-isothermal PFR with heat exchange (butane isomerization; C and T on n_nodes nodes)"
    )
    Config = B2Config
    FIELDS = ("C", "T")
    INPUTS = ("C_in", "F", "T_a", "T_in")
    OUTPUTS = ("C_out", "T_out")
    OUTPUT_NODES = ((0, -1), (1, -1))  # the outlet
    UNITS = {
        "C": "mol/L",
        "T": "K",
        "C_in": "mol/L",
        "F": "L/s",
        "T_a": "K",
        "T_in": "K",
        "C_out": "mol/L",
        "T_out": "K",
        "t": "s",
    }

    config: B2Config

    def __init__(self, config=None):
        super().__init__(config)
        c = self.config
        self.physics = NonIsothermalPFR(
            dz=c.volume / c.n_nodes,
            rho_cp=c.rho_cp,
            ua=c.ua,
            delta_h=c.delta_h,
            k0=c.k0,
            activation_energy=c.activation_energy,
            gas_constant=c.gas_constant,
        )

    def state_bounds(self):
        c = self.config
        lo = np.stack([np.full(c.n_nodes, c.c_bounds[0]), np.full(c.n_nodes, c.t_bounds[0])])
        hi = np.stack([np.full(c.n_nodes, c.c_bounds[1]), np.full(c.n_nodes, c.t_bounds[1])])
        return lo, hi

    def input_bounds(self):
        c = self.config
        bounds = [c.c_in_bounds, c.flow_bounds, c.t_a_bounds, c.t_in_bounds]
        return np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])

    def steady_state(self, u) -> np.ndarray:
        """The state at which rhs(x, u) = 0 (the reactor after a long time at constant input)."""
        u = np.asarray(u, dtype=float)
        shape = self.state_shape
        guess = np.stack([np.full(self.n_nodes, u[0]), np.full(self.n_nodes, u[3])])
        scale = np.abs(guess)

        def residual(y):
            return self.rhs(y.reshape(shape) * scale, u, NUMPY_OPS).ravel()

        y, info, ok, msg = fsolve(residual, np.ones(guess.size), full_output=True, xtol=1e-13)
        if ok != 1:
            raise PlantSimulationError(f"plant b2: no steady state found for input {u.tolist()}: {msg}")
        return y.reshape(shape) * scale

    def setpoint(self, k):
        c = self.config
        return np.array(
            [
                setpoint_schedule(k, c.c_out_setpoint_changes, c.c_out_setpoint),
                setpoint_schedule(k, c.t_out_setpoint_changes, c.t_out_setpoint),
            ]
        )

    def output_weights(self):
        return np.array([self.config.weight_c_out, self.config.weight_t_out])

    def input_move_weights(self):
        c = self.config
        return np.array([c.weight_c_in, c.weight_flow, c.weight_t_a, c.weight_t_in])
