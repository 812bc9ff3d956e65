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
from .registry import Registry
from .surrogates import from_torch
from .version import __version__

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
