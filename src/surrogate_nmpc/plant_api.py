"""Everything a plant plugin imports, from one public module: `from surrogate_nmpc.plant_api import ...`.

Each name is re-exported from where it lives (the deep paths keep working); see
`docs/writing-plugins.md`."""

from __future__ import annotations

from .errors import PlantSimulationError
from .hookspecs import hookimpl
from .interfaces.component import modules_available
from .interfaces.plant import Plant, PlantConfig, setpoint_schedule
from .physics.ops import NUMPY_OPS, ArrayOps, ops_for, ops_named
from .physics.transport import upwind_difference
from .plants.grid import SteadyStartPlant
from .plants.simulation import BackwardEulerPlant, MethodOfLinesPlant

__all__ = [
    "NUMPY_OPS",
    "ArrayOps",
    "BackwardEulerPlant",
    "MethodOfLinesPlant",
    "Plant",
    "PlantConfig",
    "PlantSimulationError",
    "SteadyStartPlant",
    "hookimpl",
    "modules_available",
    "ops_for",
    "ops_named",
    "setpoint_schedule",
    "upwind_difference",
]
