"""Plant: the process being controlled — its discretized physics, bounds, NMPC settings and simulator."""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

import numpy as np
from pydantic import ConfigDict, Field, model_validator

from ..errors import ConfigError
from ..physics.ops import ArrayOps, ops_for
from .component import Component, ComponentConfig


def setpoint_schedule(k: int, changes: list[tuple[int, float]], initial: float) -> float:
    """Piecewise-constant setpoint: `initial`, then each (step, value) from that step on."""
    value = initial
    for step, new in sorted(changes):
        if k >= step:
            value = new
    return value


def _sets(option, k: int, value: float) -> bool:
    """Whether a setpoint option (a number, or (step, value) changes) can give `value` at step k:
    which option a message about that setpoint names."""
    if isinstance(option, list):
        return any(step <= k and new == value for step, new in option)
    return isinstance(option, (int, float)) and not isinstance(option, bool) and option == value


class PlantConfig(ComponentConfig):
    """NMPC settings every plant has; plants add their physical constants.

    The options split in two. *Controller* options (named in `CONTROLLER_FIELDS`: horizons, weights,
    setpoints, bounds, initial values) shape the control problem but not the plant's step. Every
    other option is *physics*: it changes the step (constants, dt, the grid), so a surrogate trained
    with other values of it is refused (`physics_options`). A plant adds its own controller options
    to the set; an option it does not declare counts as physics, the safe side.
    """

    # a NaN or infinite bound, initial value or setpoint would only fail inside the solver
    model_config = ConfigDict(allow_inf_nan=False)

    #: options that never change the step x_k -> x_{k+1}; every other option is physics
    CONTROLLER_FIELDS: ClassVar[frozenset[str]] = frozenset(
        {"prediction_horizon", "control_horizon", "n_steps"}
    )

    dt: float = Field(gt=0, description="sampling time")
    prediction_horizon: int = Field(gt=0, description="P, steps predicted by the controller")
    control_horizon: int = Field(gt=0, description="M, free input moves; inputs are held after M")
    n_steps: int = Field(gt=0, description="closed-loop steps of the benchmark")

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs):
        super().__pydantic_init_subclass__(**kwargs)
        unknown = sorted(cls.CONTROLLER_FIELDS - set(cls.model_fields))
        if unknown:  # a typo would quietly make that option physics, or hide a removed one
            raise TypeError(f"{cls.__name__}.CONTROLLER_FIELDS names no option {', '.join(unknown)}")

    #: the largest value of an option where a bound is natural: far past any NMPC problem solved online
    #: (a 10,000-step horizon of the smallest plant is already gigabytes), so that a typo such as
    #: prediction_horizon = 100000000 is refused at once, before the size estimate (`sizes`)
    OPTION_CAPS: ClassVar[dict[str, int]] = {
        "prediction_horizon": 10_000,
        "control_horizon": 10_000,
        "n_steps": 1_000_000,
        "n_nodes": 10_000,
    }

    @model_validator(mode="after")
    def _within_caps(self):
        for name, cap in self.OPTION_CAPS.items():
            value = getattr(self, name, None)
            if isinstance(value, int) and value > cap:
                raise ValueError(f"{name} = {value} is above its cap of {cap:,}")
        return self

    @model_validator(mode="after")
    def _consistent(self):
        """A control horizon past the prediction horizon, a (low, high) pair the wrong way round, or a
        setpoint change (`*setpoint_changes`: (step, value) pairs) at a negative step is refused: the
        controller would otherwise quietly use other values than the ones recorded."""
        if self.control_horizon > self.prediction_horizon:
            raise ValueError(
                f"control_horizon ({self.control_horizon}) cannot exceed prediction_horizon "
                f"({self.prediction_horizon}): inputs are only free within the prediction"
            )
        for name, value in self:
            if name.endswith("setpoint_changes") and isinstance(value, list):
                for step, new in value:
                    if step < 0:
                        raise ValueError(
                            f"{name}: the change to {new!r} at step {step} is at a negative step; "
                            "steps count from 0"
                        )
            if (
                name.endswith("_bounds")
                and isinstance(value, tuple)
                and len(value) == 2
                and value[0] > value[1]
            ):
                raise ValueError(
                    f"{name}: the lower bound {value[0]!r} is above the upper bound {value[1]!r}"
                )
        return self

    def physics_options(self) -> dict:
        """The options that change the step (all but `CONTROLLER_FIELDS`), as JSON values."""
        values = self.model_dump(mode="json")
        return {name: values[name] for name in type(self).model_fields if name not in self.CONTROLLER_FIELDS}


class Plant(Component):
    """A spatially discretized process with states shaped (n_fields, n_nodes).

    Subclasses give the physics as `rhs` (time derivative of the accumulated quantity at every node)
    and optionally `accumulation` (the quantity under d/dt, the state itself by default); the
    backward-Euler step residual used by the NLP, the training loss and implicit simulators is
    derived from them once, here.
    """

    Config: ClassVar[type[PlantConfig]] = PlantConfig
    PROVIDES = frozenset({"plant"})

    #: names of the state fields, of the inputs (in order) and of the controlled outputs
    FIELDS: ClassVar[tuple[str, ...]] = ()
    INPUTS: ClassVar[tuple[str, ...]] = ()
    OUTPUTS: ClassVar[tuple[str, ...]] = ()
    #: units of fields, inputs and outputs, by name
    UNITS: ClassVar[dict[str, str]] = {}
    #: each output is the state at (field index, node index); a negative node counts from the last
    #: node, as Python's indices do, so that the outlet stays the outlet whatever `n_nodes` is
    OUTPUT_NODES: ClassVar[tuple[tuple[int, int], ...]] = ()
    #: the folder of the plant's shipped surrogate models, relative to the folder of the module that
    #: defines the class: `<MODELS>/<NAME>-<surrogate>.json` (and its `.safetensors`) is what
    #: `--surrogate pinn` loads when no model file is given (`surrogates.neural.shipped_model`)
    MODELS: ClassVar[str | None] = "models"

    config: PlantConfig

    # ---- physics -------------------------------------------------------------------------
    @abstractmethod
    def rhs(self, x, u, ops: ArrayOps):
        """d(accumulation)/dt at every node, shaped like `x`."""

    def accumulation(self, x, u, ops: ArrayOps):
        """The quantity under d/dt at every node, shaped like x (..., n_fields, n_nodes): the state
        itself unless the plant's balances accumulate something else (b3's molar holdups)."""
        return x

    def step_residual(self, x_next, x, u, ops: ArrayOps | None = None):
        """Backward Euler over one sampling step; zero when x_next follows x under input u."""
        ops = ops or ops_for(x_next)
        return (self.accumulation(x_next, u, ops) - self.accumulation(x, u, ops)) / self.config.dt - self.rhs(
            x_next, u, ops
        )

    # ---- shapes, bounds, operating point ---------------------------------------------------
    @property
    @abstractmethod
    def n_nodes(self) -> int: ...

    @property
    def grid_spacing(self) -> float:
        """Δz of the uniform grid: inlet at z_0 = 0, nodes at z_v = v Δz (used by pyomo.dae models)."""
        raise NotImplementedError(f"plant {self.NAME!r} does not declare its grid spacing")

    @property
    def state_shape(self) -> tuple[int, int]:
        return (len(self.FIELDS), self.n_nodes)

    @property
    def n_states(self) -> int:
        return len(self.FIELDS) * self.n_nodes

    @property
    def n_inputs(self) -> int:
        return len(self.INPUTS)

    @property
    def n_outputs(self) -> int:
        return len(self.OUTPUTS)

    @abstractmethod
    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper state bounds, each shaped `state_shape`."""

    def state_domain(self) -> tuple[np.ndarray | float, np.ndarray | float]:
        """Where the physics is defined (lower, upper; broadcast to `state_shape`), which may be wider
        than the state bounds: the physics-informed loss never evaluates the residual outside it."""
        return -np.inf, np.inf

    @abstractmethod
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper input bounds, each shaped (n_inputs,)."""

    @abstractmethod
    def initial_state(self) -> np.ndarray:
        """The state the closed loop starts from, (n_fields, n_nodes) in the plant's units."""

    @abstractmethod
    def initial_input(self) -> np.ndarray:
        """The input applied before the first step (u_previous of the first solve)."""

    @abstractmethod
    def setpoint(self, k: int) -> np.ndarray:
        """Setpoints of the controlled outputs at closed-loop step k."""

    def output_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the controlled outputs: the state bounds at their nodes."""
        lo, hi = self.state_bounds()
        return np.asarray(self.outputs(lo), dtype=float), np.asarray(self.outputs(hi), dtype=float)

    def setpoint_outside_bounds(self, setpoint) -> tuple[int, str] | None:
        """(output index, 'C_out = 1.5 is outside its bounds [0.1, 1]') for the first setpoint that
        no state within the state bounds reaches; None when every one lies within the output bounds."""
        lo, hi = self.output_bounds()
        for j, (name, value, low, high) in enumerate(zip(self.OUTPUTS, setpoint, lo, hi)):
            if not low <= value <= high:
                return j, f"{name} = {value:g} is outside its bounds [{low:g}, {high:g}]"
        return None

    def check_setpoint_schedule(self, n_steps: int) -> None:
        """Refuse a schedule (`setpoint(k)` for k < n_steps) with a setpoint outside the output
        bounds, naming the plant option that sets it: the controller could never reach it."""
        previous = None
        for k in range(n_steps):
            setpoint = np.asarray(self.setpoint(k), dtype=float)
            if previous is not None and np.array_equal(setpoint, previous):
                continue
            previous = setpoint
            outside = self.setpoint_outside_bounds(setpoint)
            if outside is not None:
                j, problem = outside
                options = [
                    name for name, value in self.config if "setpoint" in name and _sets(value, k, setpoint[j])
                ]
                where = f"plant.options.{options[0]}" if options else "plant.options"
                raise ConfigError(
                    f"{where}: the setpoint from step {k} on, {problem} (the state bounds at the "
                    "output's node): setpoints must lie within the output bounds"
                )

    @abstractmethod
    def output_weights(self) -> np.ndarray:
        """L_m of the tracking term, per output."""

    @abstractmethod
    def input_move_weights(self) -> np.ndarray:
        """W_l of the input-move term, per input."""

    def outputs(self, x):
        """Controlled outputs of a state: an array for numpy input, a list of entries otherwise."""
        values = [x[..., f, v] for f, v in self.OUTPUT_NODES]
        return np.array(values) if isinstance(x, np.ndarray) else values

    # ---- simulation -----------------------------------------------------------------------
    @abstractmethod
    def simulate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance the real plant by one sampling time under constant input u."""

    def simulate_with_sensitivities(
        self, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`simulate` with the exact derivatives of the result: (x_next, d x_next/d x, d x_next/d u),
        the Jacobians flattened to (n_states, n_states) and (n_states, n_inputs)."""
        raise NotImplementedError(f"plant {self.NAME!r} gives no simulation sensitivities")

    def simulate_horizon(self, x0: np.ndarray, u_steps: np.ndarray) -> np.ndarray:
        """The plant's model over a horizon (single shooting's rollout): x_0..x_P shaped (P+1, fields,
        nodes) under inputs u_steps (P, n_inputs). `simulate` step by step unless the plant integrates
        a whole horizon faster (method-of-lines plants: CVODES in one call)."""
        xs = [np.asarray(x0, dtype=float)]
        for u in u_steps:
            xs.append(self.simulate(xs[-1], u))
        return np.stack(xs)

    def simulate_horizon_with_sensitivities(
        self, x0: np.ndarray, u_steps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`simulate_horizon` with every step's exact derivatives: (x_0..x_P, d x_{k+1}/d x_k shaped
        (P, n_states, n_states), d x_{k+1}/d u_k shaped (P, n_states, n_inputs)), from
        `simulate_with_sensitivities` step by step unless the plant does a whole horizon at once."""
        xs, a, b = [np.asarray(x0, dtype=float)], [], []
        for u in u_steps:
            x_next, a_k, b_k = self.simulate_with_sensitivities(xs[-1], u)
            xs.append(x_next)
            a.append(a_k)
            b.append(b_k)
        return np.stack(xs), np.stack(a), np.stack(b)

    def predict_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of the discrete (backward Euler) model, solved numerically; used for initial guesses."""
        from ..numerics.steppers import solve_backward_euler_step  # scipy, only once a plant is stepped

        return solve_backward_euler_step(self, x, u)
