"""JSON as the records write it: strict (no NaN or Infinity, which strict parsers refuse), numpy
values as plain numbers, every file replaced whole."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..safe_writes import write_text


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def strict_json(data, **dump_options) -> str:
    """`data` as strict JSON: a NaN or infinite number is written as null (no value: an average of no
    steps, say), since `NaN` and `Infinity` are no JSON and strict parsers refuse them."""

    def finite(value):
        if isinstance(value, (np.ndarray, np.generic)):
            value = _json_default(value)
        if isinstance(value, float):
            return value if math.isfinite(value) else None
        if isinstance(value, dict):
            return {key: finite(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [finite(item) for item in value]
        return value

    return json.dumps(finite(data), allow_nan=False, default=_json_default, **dump_options)


def write_json(path: Path, data, before_rename=None) -> None:
    """Write a JSON file whole or not at all (a reader never sees half of it, a kill or a full disk
    leaves the old one), as strict JSON; `before_rename` as `safe_writes.write_files` takes it."""
    write_text(path, strict_json(data, indent=2) + "\n", before_rename=before_rename)


def read_json(path: Path):
    """A JSON file's contents, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
