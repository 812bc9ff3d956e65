"""Benchmark 3 of the reference study: methane steam reforming PFR, simulated by its own backward-Euler step.

The numbers are the reference study's (its Appendix A); each one is a config field so users can vary them.
"""

from __future__ import annotations

import itertools

import numpy as np
from pydantic import Field
from scipy.optimize import root

from ..errors import PlantSimulationError
from ..interfaces.component import ComponentConfig
from ..interfaces.plant import PlantConfig, setpoint_schedule
from ..physics.ops import NUMPY_OPS
from ..physics.steam_reformer import (
    CH4,
    CO,
    H2,
    SPECIES,
    XU_FROMENT_KINETICS,
    EquilibriumRoute,
    SteamReformerPFR,
)
from .grid import SteadyStartPlant
from .simulation import BackwardEulerPlant


class XuFromentKinetics(ComponentConfig):
    """(pre-exponential factor, activation energy or adsorption enthalpy in kJ/mol), bar basis."""

    k1: tuple[float, float] = XU_FROMENT_KINETICS["k1"]
    k2: tuple[float, float] = XU_FROMENT_KINETICS["k2"]
    k3: tuple[float, float] = XU_FROMENT_KINETICS["k3"]
    K_CO: tuple[float, float] = XU_FROMENT_KINETICS["K_CO"]
    K_H2: tuple[float, float] = XU_FROMENT_KINETICS["K_H2"]
    K_CH4: tuple[float, float] = XU_FROMENT_KINETICS["K_CH4"]
    K_H2O: tuple[float, float] = XU_FROMENT_KINETICS["K_H2O"]


class B3Config(PlantConfig):
    # the bounds_* options set how the state bounds are computed: the box, not the step
    CONTROLLER_FIELDS = PlantConfig.CONTROLLER_FIELDS | {
        *("f_ch4_in_bounds", "f_h2o_in_bounds", "t_in_bounds", "u_initial"),
        *("f_ch4_out_setpoint", "f_h2_out_setpoint", "f_h2_out_setpoint_changes", "f_co_out_setpoint"),
        *("weight_f_ch4_out", "weight_f_h2_out", "weight_f_co_out"),
        *("weight_f_ch4_in", "weight_f_h2o_in", "weight_t_in"),
        *("bounds_grid_points", "bounds_margin_relative", "bounds_margin_absolute", "bounds_min_fraction"),
    }

    dt: float = Field(0.004, gt=0, description="s (residence time about 0.015 s)")
    prediction_horizon: int = Field(30, gt=0)
    control_horizon: int = Field(10, gt=0)
    n_steps: int = Field(50, gt=0)
    n_nodes: int = Field(50, ge=2)
    length: float = Field(2.2, gt=0, description="cm")
    area: float = Field(0.785, gt=0, description="cm²")
    catalyst_density: float = Field(2.835, gt=0, description="g/cm³ of bed")
    pressure: float = Field(10.1325, gt=0, description="bar (10 atm)")
    h2_cofeed: float = Field(1.25, gt=0, description="F_H2,in / F_CH4,in of the feed")
    equilibrium: EquilibriumRoute = Field(
        "van-t-hoff", description="K1..K3 by the paper's van't Hoff route (eqs A.7–A.12) or Xu–Froment's fits"
    )
    kinetics: XuFromentKinetics = Field(default_factory=XuFromentKinetics)
    f_ch4_in_bounds: tuple[float, float] = (1.56, 6.22)
    f_h2o_in_bounds: tuple[float, float] = (4.67, 18.67)
    t_in_bounds: tuple[float, float] = (838.0, 858.0)
    u_initial: tuple[float, float, float] = (3.11, 9.33, 848.0)
    f_ch4_out_setpoint: float = 2.639
    f_h2_out_setpoint: float = 5.69
    f_h2_out_setpoint_changes: list[tuple[int, float]] = [(15, 6.69)]
    f_co_out_setpoint: float = 0.085795
    weight_f_ch4_out: float = Field(0.379, ge=0)
    weight_f_h2_out: float = Field(0.176, ge=0)
    weight_f_co_out: float = Field(11.7, ge=0)
    weight_f_ch4_in: float = Field(0.321, ge=0)
    weight_f_h2o_in: float = Field(0.107, ge=0)
    weight_t_in: float = Field(1.18e-3, ge=0)
    bounds_grid_points: int = Field(3, ge=2, description="steady states per input axis over the input box")
    bounds_margin_relative: float = Field(0.1, ge=0, description="margin as a fraction of each node's range")
    bounds_margin_absolute: float = Field(1e-3, ge=0, description="mmol/s added to the margin")
    bounds_min_fraction: float = Field(
        0.5,
        gt=0,
        lt=1,
        description="the lower bound never falls below this fraction of the smallest steady flow",
    )


class SteamReformerPlant(SteadyStartPlant, BackwardEulerPlant):
    NAME = "b3"
    DESCRIPTION = "Benchmark 3: methane steam reforming PFR, Xu–Froment kinetics (5 molar flows on 50 nodes)"
    Config = B3Config
    FIELDS = tuple(f"F_{s}" for s in SPECIES)
    INPUTS = ("F_CH4_in", "F_H2O_in", "T_in")
    OUTPUTS = ("F_CH4_out", "F_H2_out", "F_CO_out")
    OUTPUT_NODES = ((CH4, -1), (H2, -1), (CO, -1))  # the outlet
    UNITS = {
        **{f: "mmol/s" for f in FIELDS},
        "F_CH4_in": "mmol/s",
        "F_H2O_in": "mmol/s",
        "T_in": "K",
        **{y: "mmol/s" for y in OUTPUTS},
        "t": "s",
    }

    config: B3Config

    def __init__(self, config=None):
        super().__init__(config)
        c = self.config
        self.physics = SteamReformerPFR(
            dz=c.length / c.n_nodes,
            area=c.area,
            catalyst_density=c.catalyst_density,
            pressure=c.pressure,
            h2_cofeed=c.h2_cofeed,
            kinetics=tuple(getattr(c.kinetics, name) for name in XU_FROMENT_KINETICS),
            equilibrium=c.equilibrium,
        )
        self._state_bounds = None

    def accumulation(self, x, u, ops):
        return self.physics.accumulation(x, u, ops)

    def input_bounds(self):
        c = self.config
        bounds = [c.f_ch4_in_bounds, c.f_h2o_in_bounds, c.t_in_bounds]
        return np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])

    def steady_state(self, u) -> np.ndarray:
        """The flows at which rhs(x, u) = 0, marched node by node: with upwind differences node v
        depends only on node v-1, so each node is a 5-unknown system started from its upstream flows."""
        u = np.asarray(u, dtype=float)
        temp = u[2:3]
        upstream = self.physics.inlet_flows(u, NUMPY_OPS)[:, 0]
        volume = self.physics.area * self.physics.dz
        nodes = []
        for v in range(self.n_nodes):
            scale = np.maximum(upstream, 1e-3 * upstream.sum())

            def residual(y, upstream=upstream, scale=scale):
                flows = (y * scale)[:, None]
                return self.physics.balance(flows, upstream[:, None], temp, NUMPY_OPS)[:, 0] * volume / scale

            with np.errstate(all="ignore"):  # trial points may leave the physics' domain; judged below
                sol = root(residual, upstream / scale, method="hybr", tol=1e-12)
            # judged by the residual: MINPACK reports "no good progress" when it stalls at round-off
            if not np.all(sol.x > 0) or not np.max(np.abs(sol.fun)) < 1e-10:
                raise PlantSimulationError(
                    f"plant b3: no steady state found at node {v + 1} for input {u.tolist()}: {' '.join(sol.message.split())}"
                )
            upstream = sol.x * scale
            nodes.append(upstream)
        return np.stack(nodes, axis=-1)

    def state_domain(self):
        """Positive flows well away from zero: the rates divide by powers of p_H2 up to 3.5, so the
        physics-informed loss must not evaluate them at vanishing flows (half the lower bounds)."""
        return 0.5 * self.state_bounds()[0], np.inf

    def state_bounds(self):
        """Node-wise min/max of the steady-state profiles over a grid on the input box (paper Fig. A.1),
        widened by a margin; the lower bound stays a fraction of the smallest steady flow, so every F_s > 0."""
        if self._state_bounds is None:
            c = self.config
            u_lo, u_hi = self.input_bounds()
            axes = [np.linspace(a, b, c.bounds_grid_points) for a, b in zip(u_lo, u_hi)]
            profiles = np.stack([self.steady_state(np.array(u)) for u in itertools.product(*axes)])
            lo, hi = profiles.min(axis=0), profiles.max(axis=0)
            margin = c.bounds_margin_relative * (hi - lo) + c.bounds_margin_absolute
            self._state_bounds = (np.maximum(lo - margin, c.bounds_min_fraction * lo), hi + margin)
        lo, hi = self._state_bounds
        return lo.copy(), hi.copy()

    def setpoint(self, k):
        c = self.config
        return np.array(
            [
                c.f_ch4_out_setpoint,
                setpoint_schedule(k, c.f_h2_out_setpoint_changes, c.f_h2_out_setpoint),
                c.f_co_out_setpoint,
            ]
        )

    def output_weights(self):
        c = self.config
        return np.array([c.weight_f_ch4_out, c.weight_f_h2_out, c.weight_f_co_out])

    def input_move_weights(self):
        c = self.config
        return np.array([c.weight_f_ch4_in, c.weight_f_h2o_in, c.weight_t_in])
