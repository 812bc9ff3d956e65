"""surrogate_nmpc: neural-network surrogates in nonlinear model predictive control.

Public API, all importable from here (importing it loads no torch, CasADi or Pyomo; they load with
the components that need them):

- `Controller`: one NMPC controller for your own loop (`u = ctrl.step(x_measured)`);
  `ClosedLoop` / `build` / `run`: the controller against the plant's simulator, every step recorded.
- The five component interfaces a plugin implements: `Plant`, `Surrogate`, `Embedding`,
  `NLPBackend` (`AlgebraicNLPBackend`, `ShootingBackend`), `Transcriber`; `hookimpl` marks the
  hooks that register them.
- The configuration models: `ExperimentConfig` (what a TOML file or dict holds), `ComponentConfig`
  (a component's options), `PlantConfig` (a plant's NMPC settings).
- `from_torch`: a torch module trained elsewhere as a surrogate.
- The errors, all subclasses of `SurrogateNMPCError`.
"""

from __future__ import annotations

from typing import Any

from . import surrogates
from .config import ExperimentConfig
from .controller import ClosedLoop, Controller, ControlPlan, SolveRecord, build, run
from .errors import (
    ConfigError,
    ControllerInputError,
    ControllerInUseError,
    IncompatibleCombinationError,
    ModelFileError,
    PlantSimulationError,
    ProblemTooLargeError,
    SolveError,
    SurrogateNMPCError,
    UnavailablePluginError,
    UnknownPluginError,
    UnsupportedNetworkError,
)
from .hookspecs import hookimpl
from .interfaces import (
    AlgebraicNLPBackend,
    Availability,
    CompiledNLP,
    ComponentConfig,
    Embedding,
    NLPBackend,
    Plan,
    Plant,
    PlantConfig,
    ProblemBuilder,
    ShootingBackend,
    ShootingNLP,
    SolveResult,
    SolveStatus,
    Surrogate,
    TranscribedProblem,
    Transcriber,
)
from .plugins import load_registry
from .registry import Registry
from .version import __version__


def from_torch(module: Any, plant: Any, **options: Any) -> Surrogate:
    """A bound `onnx` surrogate of a feed-forward torch module for `plant` (an instance, a class, or a
    registered name such as `"b1"` for that plant with its default options); `options` and the
    layouts: `surrogates.imported.from_torch`."""
    if isinstance(plant, str):
        plant = load_registry().get("plant", plant).cls
    return surrogates.from_torch(module, plant, **options)


__all__ = [
    "AlgebraicNLPBackend",
    "Availability",
    "ClosedLoop",
    "CompiledNLP",
    "ComponentConfig",
    "ConfigError",
    "ControlPlan",
    "Controller",
    "ControllerInputError",
    "ControllerInUseError",
    "Embedding",
    "ExperimentConfig",
    "IncompatibleCombinationError",
    "ModelFileError",
    "NLPBackend",
    "Plan",
    "Plant",
    "PlantConfig",
    "PlantSimulationError",
    "ProblemBuilder",
    "ProblemTooLargeError",
    "Registry",
    "ShootingBackend",
    "ShootingNLP",
    "SolveError",
    "SolveRecord",
    "SolveResult",
    "SolveStatus",
    "Surrogate",
    "SurrogateNMPCError",
    "TranscribedProblem",
    "Transcriber",
    "UnavailablePluginError",
    "UnknownPluginError",
    "UnsupportedNetworkError",
    "build",
    "from_torch",
    "hookimpl",
    "run",
    "__version__",
]
