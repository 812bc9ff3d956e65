"""Training checkpoints as a JSON file plus a safetensors file of tensors: nothing is ever unpickled.

A pickled checkpoint (`torch.load`) runs whatever code its file names, so a checkpoint handed over
with a run folder could take over the machine on `train --resume`. Here the tensors (weights, Adam
moments, the random generator's state) are raw arrays behind a JSON header, and everything else
is JSON. The JSON names its tensor file and that file's SHA-256, and the tensor file's name
carries the hash: a save writes the new tensor file beside the old one, then replaces the JSON
(each whole or not at all), then removes the old tensors, so a kill at any moment leaves a JSON
that describes a complete tensor file, and a full disk leaves the earlier checkpoint as it was.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..errors import ConfigError, DiskFullError
from ..records.json_files import write_json
from ..safe_writes import disk_full, write_bytes
from ..user_files import read_bytes, read_json

FORMAT = "surrogate-nmpc-checkpoint"
FORMAT_VERSION = 1


def _tensor_files(path: Path):
    """The tensor files a save of `path` may have written: `<stem>-<16 hex digits>.safetensors`."""
    return path.parent.glob(f"{path.stem}-{'[0-9a-f]' * 16}.safetensors")


def save_checkpoint(path: Path, tensors: dict, info: dict) -> None:
    """Write `tensors` (name -> torch tensor) and `info` (JSON data) as the checkpoint `path`."""
    from safetensors.torch import save

    data = save({name: t.detach().cpu().contiguous() for name, t in tensors.items()})
    sha256 = hashlib.sha256(data).hexdigest()
    tensor_path = path.with_name(f"{path.stem}-{sha256[:16]}.safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not tensor_path.exists()  # else the earlier checkpoint's own tensors: never removed here
    try:
        write_bytes(tensor_path, data)
        write_json(
            path,
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "tensors": {"file": tensor_path.name, "sha256": sha256},
                **info,
            },
        )
    except BaseException as exc:
        if new:
            tensor_path.unlink(missing_ok=True)
        if isinstance(exc, DiskFullError):
            kept = "the earlier checkpoint is kept as it was" if path.exists() else "no checkpoint is left"
            raise disk_full([path], kept) from None
        raise
    for old in _tensor_files(path):
        if old != tensor_path:
            old.unlink(missing_ok=True)


def load_checkpoint(path: Path) -> tuple[dict, dict]:
    """(info, tensors) of the checkpoint `path`, or a one-line `ConfigError` saying why it cannot be used."""
    from safetensors.torch import load

    if not path.is_file():
        raise ConfigError(f"nothing to resume: {path} does not exist (train without --resume first)")
    try:
        info = read_json(path, "checkpoint")
    except ConfigError as exc:  # not a small regular UTF-8 JSON file
        raise ConfigError(f"cannot resume from {path}: {exc}") from None
    if (
        not isinstance(info, dict)
        or info.get("format") != FORMAT
        or info.get("format_version") != FORMAT_VERSION
    ):
        raise ConfigError(f"cannot resume from {path}: it is not a version-{FORMAT_VERSION} {FORMAT} file")
    try:
        tensor_path, sha256 = path.with_name(info["tensors"]["file"]), info["tensors"]["sha256"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"cannot resume from {path}: missing or malformed entry {exc}") from None
    if not tensor_path.is_file():
        raise ConfigError(f"cannot resume from {path}: its tensor file {tensor_path.name} does not exist")
    data = read_bytes(tensor_path, f"cannot resume from {path}: its tensor file")
    if hashlib.sha256(data).hexdigest() != sha256:
        raise ConfigError(
            f"cannot resume from {path}: {tensor_path.name} is not the tensor file it was written with (SHA-256 differs)"
        )
    try:
        tensors = load(data)
    except Exception as exc:  # safetensors raises its own error types for every malformed header
        raise ConfigError(
            f"cannot resume from {path}: {tensor_path.name} is not a readable safetensors file: {exc}"
        ) from None
    return info, tensors
