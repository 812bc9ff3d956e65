"""Experiment configuration: pydantic models that TOML files map onto one to one.

    steps = 20                      # optional: fewer closed-loop steps than the benchmark's
    [plant]
    name = "b1"
    [plant.options]                 # validated against the plant's own Config
    control_horizon = 10
    [backend]
    name = "casadi-ipopt"
    options = { tol = 1e-8 }

A component may also be given by name alone: `embedding = "mechanistic"`.
"""

from __future__ import annotations

import datetime
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, field_validator

from .errors import ConfigError
from .interfaces import KINDS
from .interfaces.component import refuse_booleans_as_numbers

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ComponentChoice(BaseModel):
    """One component of an experiment: its registered name and its options (checked against that
    component's own `Config`)."""

    model_config = ConfigDict(extra="forbid")

    name: str
    options: dict[str, Any] = Field(default_factory=dict)


def _choice(value):
    return {"name": value} if isinstance(value, str) else value


class ExperimentConfig(BaseModel):
    """A whole experiment, as a TOML file or a dict holds it: which plant, surrogate, embedding, backend
    and transcriber (each a `ComponentChoice`, or a name alone), how many closed-loop steps, and what a
    failed solve does. `build`, `Controller` and `surrogate-nmpc run` take it; unknown keys are errors.
    The run's `summary.json` records it resolved (every option with its value)."""

    model_config = ConfigDict(extra="forbid")

    plant: ComponentChoice
    embedding: ComponentChoice = ComponentChoice(name="mechanistic")
    backend: ComponentChoice | None = Field(
        None, description="default: casadi-ipopt, or the first available backend that suits the other choices"
    )
    transcriber: ComponentChoice = ComponentChoice(name="direct")
    surrogate: ComponentChoice | None = None
    steps: int | None = Field(None, gt=0, description="closed-loop steps; default: the benchmark's")
    fail_on_solve_error: StrictBool = Field(
        False, description="stop at the first failed solve instead of falling back to the previous plan"
    )

    _coerce = field_validator(*KINDS, mode="before")(classmethod(lambda cls, v: _choice(v)))
    _no_booleans = field_validator("steps", mode="before")(classmethod(refuse_booleans_as_numbers))


def describe_validation_error(error: ValidationError, prefix: str = "") -> str:
    """One line per problem: the field's dotted path, the bad value and what is allowed."""
    lines = []
    for item in error.errors():
        path = ".".join(str(p) for p in (prefix, *item["loc"]) if p != "")
        got = item.get("input")
        if item["type"] == "extra_forbidden":
            lines.append(f"{path}: unknown option (value {got!r})")
        elif item["type"] == "missing":
            lines.append(f"{path}: required but missing")
        else:
            lines.append(f"{path}: {item['msg']} (got {got!r})")
    return "; ".join(lines)


def validate_options(config_cls, options: dict[str, Any], where: str, allowed_hint: str = ""):
    """Validate a component's options, turning pydantic's error into a ConfigError naming `where`."""
    try:
        return config_cls.model_validate(options)
    except ValidationError as exc:
        message = describe_validation_error(exc, where)
        if any(e["type"] == "extra_forbidden" for e in exc.errors()):
            message += f" (allowed options: {', '.join(sorted(config_cls.model_fields)) or 'none'})"
        raise ConfigError(message) from None


def experiment_config(data: dict[str, Any]) -> ExperimentConfig:
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(describe_validation_error(exc)) from None


def load_config_file(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """Read a TOML experiment file as a dict (validated later, once CLI overrides are merged in);
    `user_files.read_toml` refuses anything but a small regular UTF-8 TOML file in one line."""
    from .user_files import read_toml

    return read_toml(path, what)


def parse_value(text: str) -> Any:
    """A command-line VALUE: a TOML value where it parses (`1e-6`, `20`, `true`, `[1, 2]`, `"text"`,
    `{ a = 1 }`), else JSON (`null`, `{"a": 1}`), else the text itself (`ipopt`)."""
    try:
        value = tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        pass
    else:
        return text if isinstance(value, (datetime.date, datetime.time)) else value  # dates: as written
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def key_value(item: str, flag: str) -> tuple[str, Any]:
    """KEY=VALUE with VALUE read by `parse_value` (TOML, else JSON, else the string)."""
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise ConfigError(f"{flag} {item!r}: write KEY=VALUE")
    return key.strip(), parse_value(value.strip())


def apply_settings(data: dict[str, Any], items: list[str], flag: str = "--set") -> dict[str, Any]:
    """`--set KEY=VALUE` items written into an experiment dict: a dotted KEY (`plant.options.k=2`,
    `steps=10`) names a table path, created where missing; a component given by name alone
    (`plant = "b1"`) becomes a table. Returns `data`, changed in place."""
    for item in items:
        key, value = key_value(item, flag)
        parts = key.split(".")
        if not all(parts):
            raise ConfigError(f"{flag} {item!r}: {key!r} is not a dotted key such as plant.options.k")
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part, {})
            if depth == 0 and part in KINDS and isinstance(child, str):
                child = {"name": child}
            if not isinstance(child, dict):
                raise ConfigError(f"{flag} {item!r}: {'.'.join(parts[: depth + 1])} is not a table")
            node[part] = child
            node = child
        node[parts[-1]] = value
    return data
