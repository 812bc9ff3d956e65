"""Model files: weights in safetensors, everything else in a JSON file beside it (same stem).

Nothing is ever unpickled: safetensors holds raw little-endian arrays behind a JSON header, and the
metadata is JSON. A file is refused with a `ModelFileError` that says what is wrong when it is
unreadable, when the weights are not the ones the metadata was written for (SHA-256), when its
tensors do not have the shapes its architecture implies, when a weight or scaling value is NaN or
infinite, or when it was trained for another surrogate or another plant discretization (plant
name, fields, inputs, nodes).

A model file records the plant's full configuration (`plant.config`). Binding it to a plant whose
*physics* options (`PlantConfig.physics_options`: constants, Δt, the grid; not horizons, weights,
setpoints or bounds) differ is refused in one line naming every differing option, unless the
caller allows it (the surrogate option `allow_config_mismatch`). An option the record lacks (added
to the plant since the model was written) is compared at its default. Files written before the
record existed carry only the name, fields, inputs, nodes and Δt: they still load, checked on those.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import TypeAdapter, ValidationError
from pydantic_core import to_jsonable_python

from ..errors import ConfigError, ModelFileError
from ..networks.description import MAX_PARAMETERS, Scaling
from ..safe_writes import write_files
from ..user_files import MAX_TEXT_BYTES, checked_path, read_json
from ..version import __version__
from .architecture import Architecture, checked_parameter_shapes

FORMAT = "surrogate-nmpc-model"
FORMAT_VERSION = 1
WEIGHTS_SUFFIX = ".safetensors"
METADATA_SUFFIX = ".json"

_ARCHITECTURE = TypeAdapter(Architecture)


def model_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, metadata) for a path to either file or to their common stem."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (WEIGHTS_SUFFIX, METADATA_SUFFIX) else path
    return stem.with_name(stem.name + WEIGHTS_SUFFIX), stem.with_name(stem.name + METADATA_SUFFIX)


def plant_signature(plant) -> dict:
    """What a model must agree on with the plant it is bound to (Δt only where no config is recorded)."""
    return {
        "name": plant.NAME,
        "fields": list(plant.FIELDS),
        "inputs": list(plant.INPUTS),
        "n_nodes": plant.n_nodes,
        "dt": plant.config.dt,
    }


#: entries of the signature that fix the network's shapes: never allowed to differ
STRUCTURE = ("name", "fields", "inputs", "n_nodes")


def physics_differences(recorded: dict, plant) -> dict[str, tuple]:
    """{option: (recorded value, the plant's value)}, JSON values, for every physics option of the
    plant that differs from the recorded config; an option the record lacks counts at its default."""
    fields = type(plant.config).model_fields
    differing = {}
    for name, value in plant.config.physics_options().items():
        if name in recorded:
            stored = recorded[name]
        elif fields[name].is_required():
            stored = None
        else:
            stored = to_jsonable_python(fields[name].get_default(call_default_factory=True))
        if stored != value:
            differing[name] = (stored, value)
    return differing


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_model(
    path: str | Path, surrogate: str, network, plant, training: dict, losses: dict
) -> tuple[Path, Path]:
    """Write `network` (a SurrogateNetwork) as `<stem>.safetensors` + `<stem>.json`, both or neither
    (the weights renamed into place first, the metadata that names their hash last); returns both paths."""
    from safetensors.numpy import save

    weights_path, meta_path = model_paths(path)
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    weights = save({k: np.ascontiguousarray(v) for k, v in network.tensors().items()})
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "surrogate": surrogate,
        "architecture": network.architecture.model_dump(),
        "plant": {**plant_signature(plant), "config": plant.config.model_dump(mode="json")},
        "scaling": network.scaling.to_json(),
        "weights": {
            "file": weights_path.name,
            "sha256": hashlib.sha256(weights).hexdigest(),
            "dtype": "float64",
        },
        "training": training,
        "losses": losses,
        "library_version": __version__,
    }
    write_files({weights_path: weights, meta_path: (json.dumps(metadata, indent=1) + "\n").encode("utf-8")})
    return weights_path, meta_path


@dataclass(frozen=True)
class ModelFile:
    """A model file read and checked for internal consistency (not yet against a plant)."""

    path: Path
    metadata: dict
    architecture: object  # FNNArchitecture | CNNArchitecture | HorizonArchitecture
    scaling: Scaling
    tensors: dict[str, np.ndarray]

    @property
    def state_shape(self) -> tuple[int, int]:
        return len(self.metadata["plant"]["fields"]), self.metadata["plant"]["n_nodes"]

    @property
    def n_inputs(self) -> int:
        return len(self.metadata["plant"]["inputs"])

    def check_matches(self, surrogate: str, plant, allow_config_mismatch: bool = False) -> dict[str, tuple]:
        """Refuse a model trained for another surrogate kind, plant or discretization, naming the
        difference, or for other physics (unless allowed); returns the physics options that differ
        ({option: (the model's value, the plant's value)}, empty when none does)."""
        if self.metadata["surrogate"] != surrogate:
            raise ModelFileError(
                f"model {self.path} is a {self.metadata['surrogate']!r} model, not {surrogate!r}"
            )
        structure, differing = self._differences(plant)
        if structure:  # the first entry that differs
            key, (stored, wanted) = next(iter(structure.items()))
            raise ModelFileError(
                f"model {self.path} does not match plant {plant.NAME!r}: it was trained with "
                f"{key} = {stored!r}, the plant has {key} = {wanted!r}"
            )
        if differing and not allow_config_mismatch:
            listed = ", ".join(f"{k} = {a!r} (the plant has {k} = {b!r})" for k, (a, b) in differing.items())
            raise ModelFileError(
                f"model {self.path} was trained on other physics of plant {plant.NAME!r}: {listed}; "
                "train a model for this configuration, or set the surrogate option allow_config_mismatch = true"
            )
        return differing

    def misfit(self, surrogate: str, plant, allow_config_mismatch: bool = False) -> str:
        """Why this model, written for this surrogate and plant, cannot be bound to this configuration
        of the plant (another grid, other physics unless allowed), in one line without the file's path;
        '' when it fits, or when it is the wrong file altogether (another surrogate or plant: an error
        of `check_matches`, not a configuration it was not trained for)."""
        structure, physics = self._differences(plant)
        if self.metadata["surrogate"] != surrogate or any(key != "n_nodes" for key in structure):
            return ""
        differing = {**structure, **({} if allow_config_mismatch else physics)}
        return "; ".join(
            f"the {surrogate} model was trained for {k} = {a!r}, not {b!r}" for k, (a, b) in differing.items()
        )

    def _differences(self, plant) -> tuple[dict[str, tuple], dict[str, tuple]]:
        """({signature entry: (the model's, the plant's)} of the entries that fix the network's shapes,
        {physics option: (the model's, the plant's)}) where they differ."""
        stored, wanted = self.metadata["plant"], plant_signature(plant)
        structure = {
            key: (stored.get(key), wanted[key]) for key in STRUCTURE if stored.get(key) != wanted[key]
        }
        recorded = stored.get("config")
        if isinstance(recorded, dict):
            differing = physics_differences(recorded, plant)
        elif stored.get("dt") != wanted["dt"]:  # a file from before the config was recorded
            differing = {"dt": (stored.get("dt"), wanted["dt"])}
        else:
            differing = {}
        return structure, {k: v for k, v in differing.items() if k not in structure}

    def build_network(self):
        """The float64 torch module with the stored weights."""
        import torch

        from .network import new_network

        network = new_network(self.architecture, self.state_shape, self.n_inputs, self.scaling)
        network.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in self.tensors.items()})
        return network.eval()


def read_model(path: str | Path) -> ModelFile:
    """The model file at `path`, checked before anything is allocated: metadata and weights are small
    regular files (`user_files`), the architecture's sizes are within its caps, and the safetensors
    header's tensors hold exactly the numbers the architecture implies; then the hash and the values."""
    weights_path, meta_path = model_paths(path)
    for p in (meta_path, weights_path):
        if not p.exists():
            raise ModelFileError(f"model file {p} does not exist")
    checked_path(weights_path, "model weights", 8 * MAX_PARAMETERS + MAX_TEXT_BYTES, ModelFileError)
    metadata = read_json(meta_path, "model metadata", ModelFileError)
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise ModelFileError(f'{meta_path} is not a surrogate-nmpc model file (no "format": "{FORMAT}")')
    if metadata.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{meta_path} has format version {metadata.get('format_version')!r}; this library reads {FORMAT_VERSION}"
        )
    missing = [
        key for key in ("surrogate", "architecture", "plant", "scaling", "weights") if key not in metadata
    ]
    if missing:
        raise ModelFileError(f"{meta_path}: missing entries {', '.join(missing)}")
    try:
        architecture = _ARCHITECTURE.validate_python(metadata["architecture"])
        plant = metadata["plant"]
        shape, n_inputs = (len(plant["fields"]), plant["n_nodes"]), len(plant["inputs"])
        expected = checked_parameter_shapes(architecture, *shape, n_inputs)
        scaling = Scaling.from_json(metadata["scaling"])
        sha256 = metadata["weights"]["sha256"]
    except ValidationError as exc:
        raise ModelFileError(f"{meta_path}: invalid architecture: {exc.errors()[0]['msg']}") from None
    except ConfigError as exc:
        raise ModelFileError(f"{meta_path}: {exc}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{meta_path}: missing or malformed entry {exc}") from None
    shapes_ok = all(a.shape == shape for a in (scaling.x_lo, scaling.x_hi)) and all(
        a.shape == (n_inputs,) for a in (scaling.u_lo, scaling.u_hi)
    )
    if not shapes_ok or np.any(scaling.x_hi <= scaling.x_lo) or np.any(scaling.u_hi <= scaling.u_lo):
        raise ModelFileError(f"{meta_path}: the scaling is not a box of the plant's state and input shapes")
    for name in ("x_lo", "x_hi", "u_lo", "u_hi"):
        if not np.all(np.isfinite(getattr(scaling, name))):
            raise ModelFileError(f"{meta_path}: the scaling's {name} has NaN or infinite values")
    # names, shapes and dtypes from the safetensors header, checked before the data is hashed or read
    stored = _header_tensors(weights_path)
    wanted = {
        f"{name}.{part}": shape for name, w, b in expected for part, shape in (("weight", w), ("bias", b))
    }
    if set(stored) != set(wanted):
        raise ModelFileError(
            f"weights {weights_path} do not match the {architecture.kind} architecture in the metadata: "
            f"missing {sorted(set(wanted) - set(stored))}, unexpected {sorted(set(stored) - set(wanted))}"
        )
    for name, needed in wanted.items():
        if stored[name] != ("F64", needed):
            raise ModelFileError(
                f"weights {weights_path}: tensor {name} is {stored[name][0]} {stored[name][1]}, "
                f"the architecture needs F64 (float64) {needed}"
            )
    if _sha256(weights_path) != sha256:
        raise ModelFileError(
            f"weights {weights_path} are not the ones {meta_path.name} was written for (SHA-256 differs)"
        )
    tensors = _read_tensors(weights_path)
    for name, tensor in tensors.items():
        if tensor.shape != wanted[name] or tensor.dtype != np.float64:  # the header said otherwise
            raise ModelFileError(f"weights {weights_path}: tensor {name} is not what its header says")
        if not np.all(np.isfinite(tensor)):  # a matching hash only says the file is the one written
            raise ModelFileError(f"weights {weights_path}: tensor {name} has NaN or infinite values")
    return ModelFile(meta_path, metadata, architecture, scaling, tensors)


def _header_tensors(weights_path: Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """{name: (dtype, shape)} of a safetensors file, from its header alone (an 8-byte little-endian
    length, then that much JSON), so that a file whose tensors do not fit the architecture is refused
    before its data is read."""
    size = weights_path.stat().st_size
    try:
        with weights_path.open("rb") as fh:
            length = int.from_bytes(fh.read(8), "little")
            if not 0 < length <= min(size - 8, MAX_TEXT_BYTES):
                raise ValueError(f"a header of {length:,} bytes in a file of {size:,}")
            header = json.loads(fh.read(length))
        return {
            key: (str(entry["dtype"]), tuple(int(n) for n in entry["shape"]))
            for key, entry in header.items()
            if key != "__metadata__"
        }
    except (OSError, ValueError, TypeError, KeyError, AttributeError, RecursionError) as exc:
        raise ModelFileError(f"weights {weights_path} are not a readable safetensors file: {exc}") from None


def _read_tensors(weights_path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    try:
        return load_file(str(weights_path))
    except Exception as exc:  # safetensors raises its own error types for every malformed header
        raise ModelFileError(f"weights {weights_path} are not a readable safetensors file: {exc}") from None
