"""The built-in surrogates `pinn` (FNN) and `picnn` (Conv1d), both trained on the physics residual only.

Binding loads a model file (the shipped one for the plant unless `model` names another) and refuses
one made for another surrogate or plant discretization, or for other physics (`model_file`). A
plant's shipped models are looked for in its own folder first (`Plant.MODELS`, next to the module
that defines the plant class: how a plugin ships them), then in the library's `models/`. What later code uses:
- `predict(x, u)`: numpy in and out, batched, physical units;
- `network`: the float64 torch module (x (B, fields, nodes), u (B, inputs)) -> x_next, scaling inside,
  for external-function embeddings and derivatives;
- `description()`: the same network as numpy layers, for algebraic formulations.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import Field

from ..errors import ModelFileError, NotBoundError, UnsupportedNetworkError
from ..interfaces.component import Availability, modules_available
from ..interfaces.surrogate import NetworkSurrogateConfig, Surrogate, batched
from ..paths import shipped_models_folder
from .architecture import CNNArchitecture, FNNArchitecture, HorizonArchitecture


def model_folders(plant) -> list[Path]:
    """Where the shipped models of a plant (a Plant, its class, or a name) are looked for, in order:
    the plant's `MODELS` folder (relative to the folder of the module defining its class), then the
    library's own `models/`."""
    folders = []
    if not isinstance(plant, str):
        cls = plant if isinstance(plant, type) else type(plant)
        module = sys.modules.get(cls.__module__)
        where = getattr(module, "__file__", None)
        if where and getattr(cls, "MODELS", None):
            folders.append(Path(where).parent / cls.MODELS)
    library = shipped_models_folder()
    return [*(f for f in folders if f.resolve() != library), library]


def shipped_model(plant, surrogate: str) -> Path:
    """The shipped model file of a plant (a Plant, its class, or a name) for a surrogate: the first of
    `model_folders` that holds `<plant>-<surrogate>.json`, else where the library would keep it (may not exist)."""
    name = plant if isinstance(plant, str) else plant.NAME
    candidates = [folder / f"{name}-{surrogate}.json" for folder in model_folders(plant)]
    return next((path for path in candidates if path.is_file()), candidates[-1])


class NeuralSurrogateConfig(NetworkSurrogateConfig):
    model: str | None = Field(
        None,
        description="model file (.json or .safetensors, or their common stem); default: the shipped model for the plant",
    )
    allow_config_mismatch: bool = Field(
        False,
        description="bind a model trained with other physics options of the plant (constants, dt); "
        "the differences are recorded with the bound model",
    )


class NeuralSurrogate(Surrogate):
    Config = NeuralSurrogateConfig
    #: pydantic model of the hyperparameters (what `surrogate-nmpc train` accepts)
    ARCHITECTURE: ClassVar[type]

    config: NeuralSurrogateConfig

    def __init__(self, config=None):
        super().__init__(config)
        self.network = None
        self.metadata: dict = {}
        self.plant = None
        self._model_path = None
        self._config_mismatch: dict = {}

    @classmethod
    def available(cls):
        return modules_available("torch", "safetensors", hint="pip install 'surrogate-nmpc[torch]'")

    @classmethod
    def plant_architecture(cls, plant) -> dict:
        """Architecture fields that come from the plant's configuration, not from the user (none here)."""
        return {}

    @staticmethod
    def architecture_misfit(architecture, plant) -> str:
        """Why a model of this surrogate, of `architecture`, cannot serve this configuration of `plant`
        beyond what the model file's signature checks, in one line; '' (none here) when it can."""
        return ""

    @classmethod
    def model_for(cls, plant_cls):
        if shipped_model(plant_cls, cls.NAME).is_file():
            return Availability(True)
        return Availability(
            False,
            f"no shipped {cls.NAME} model for {plant_cls.NAME} (train one with `surrogate-nmpc train "
            f"{plant_cls.NAME} --surrogate {cls.NAME}` and pass it with --surrogate-model PATH)",
        )

    def model_path(self, plant) -> Path:
        return Path(self.config.model) if self.config.model else shipped_model(plant, self.NAME)

    def bind(self, plant) -> None:
        from .model_file import read_model

        path = self.model_path(plant)
        if self.config.model is None and not path.is_file():
            looked = " or ".join(str(f) for f in model_folders(plant))
            raise ModelFileError(
                f"no shipped {self.NAME} model for plant {plant.NAME!r} (none in {looked}): train one with "
                f"`surrogate-nmpc train {plant.NAME} --surrogate {self.NAME}` and pass its file as option `model`"
            )
        model = read_model(path)
        self._config_mismatch = model.check_matches(self.NAME, plant, self.config.allow_config_mismatch)
        if problem := self.architecture_misfit(model.architecture, plant):
            raise ModelFileError(f"model {path}: {problem}")
        self.network, self.metadata, self.plant = model.build_network(), model.metadata, plant
        self._model_path = path

    def misfit(self, plant) -> str:
        from .model_file import read_model

        try:
            model = read_model(self.model_path(plant))
        except ModelFileError:  # missing or unreadable: `bind` says so
            return ""
        if problem := model.misfit(self.NAME, plant, self.config.allow_config_mismatch):
            return problem
        if model.metadata["surrogate"] != self.NAME:  # the wrong file, not a misfit: `bind` says so
            return ""
        return self.architecture_misfit(model.architecture, plant)

    def bound_model(self) -> dict:
        self._bound()
        bound = {"file": str(self._model_path), "weights_sha256": self.metadata["weights"]["sha256"]}
        if self._config_mismatch:  # allowed by allow_config_mismatch: {option: [the model's, the plant's]}
            bound["config_mismatch"] = {k: list(v) for k, v in self._config_mismatch.items()}
        return bound

    def _bound(self):
        if self.network is None:
            raise NotBoundError(f"surrogate {self.NAME!r} is used before `bind(plant)` loaded its model")
        return self.network

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        import torch

        network = self._bound()
        x, u, batch = batched(self.NAME, x, u, network.state_shape, network.n_inputs)
        with torch.no_grad():
            out = network(torch.tensor(x), torch.tensor(u))
        return out.numpy().reshape(*batch, *network.state_shape)

    def description(self):
        """The bound network as plain numpy layers (see `networks.description`)."""
        return self._bound().describe()


class PINNSurrogate(NeuralSurrogate):
    NAME = "pinn"
    DESCRIPTION = "physics-informed FNN on the flattened states and inputs (default 6 x 24 tanh)"
    ARCHITECTURE = FNNArchitecture


class PICNNSurrogate(NeuralSurrogate):
    NAME = "picnn"
    DESCRIPTION = (
        "physics-informed CNN: fields and broadcast inputs as channels, Conv1d layers, linear output"
    )
    ARCHITECTURE = CNNArchitecture


class HorizonSurrogate(NeuralSurrogate):
    """The whole prediction horizon from one network call (the reference paper's open question):
    x_0 and the M control moves -> x_1 .. x_P. It enters the NLP through its rollout, with the inputs
    as the only variables (transcriber `condensed` or `shooting`, embedding `efe`); there are no step
    equations to write, so the direct transcription refuses it."""

    NAME = "horizon"
    DESCRIPTION = (
        "physics-informed FNN predicting the whole horizon from x_0 and the moves (beyond the paper)"
    )
    ARCHITECTURE = HorizonArchitecture
    PROVIDES = NeuralSurrogate.PROVIDES | frozenset({"horizon-model"})
    #: the transcriptions whose inputs are the only variables (their states the rollout's)
    REQUIRES = frozenset({"rollout-transcription"})

    @classmethod
    def plant_architecture(cls, plant):
        """The horizons are the plant's: the network is made for them."""
        config = plant.config
        return {"prediction_horizon": config.prediction_horizon, "control_horizon": config.control_horizon}

    @staticmethod
    def architecture_misfit(architecture, plant):
        """A horizon model serves only the horizons it was trained for."""
        config = plant.config
        trained = (architecture.prediction_horizon, architecture.control_horizon)
        if trained == (config.prediction_horizon, config.control_horizon):
            return ""
        return (
            f"the horizon model was trained for prediction_horizon = {trained[0]}, control_horizon = "
            f"{trained[1]}, not {config.prediction_horizon}, {config.control_horizon}"
        )

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_1 under u held over the moves: the network's one-step prediction."""
        network = self._bound()
        x, u, batch = batched(self.NAME, x, u, network.state_shape, network.n_inputs)
        moves = np.repeat(u[:, None], network.control_horizon, axis=1)
        return self.predict_horizon(x, moves)[:, 0].reshape(*batch, *network.state_shape)

    def predict_horizon(self, x0: np.ndarray, moves: np.ndarray) -> np.ndarray:
        """x_1 .. x_P, (B, P, fields, nodes), from states (B, fields, nodes) and moves (B, M, n_inputs)."""
        import torch

        network = self._bound()
        with torch.no_grad():
            return network(
                torch.tensor(np.asarray(x0, dtype=float)), torch.tensor(np.asarray(moves, dtype=float))
            ).numpy()

    def description(self):
        raise UnsupportedNetworkError(
            "surrogate 'horizon' predicts the whole horizon: it has no one-step network to write as "
            "layers (use embedding efe with transcriber condensed or shooting)"
        )
