"""What every pluggable component has: a name, a pydantic config, an availability check and capabilities."""

from __future__ import annotations

import importlib.util
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator


def _takes_booleans(annotation) -> bool:
    """Whether a field's type admits true/false (or anything) somewhere in it."""
    if annotation is bool or annotation is Any:
        return True
    return any(_takes_booleans(arg) for arg in typing.get_args(annotation))


def _holds_boolean(value) -> bool:
    if isinstance(value, bool):
        return True
    if isinstance(value, (list, tuple)):
        return any(_holds_boolean(item) for item in value)
    if isinstance(value, dict):
        return any(_holds_boolean(item) for item in value.values())
    return False


def refuse_booleans_as_numbers(cls, value, info: ValidationInfo):
    """pydantic reads `true` as 1 for a number; a boolean where a number belongs is a mistake, refused."""
    field = cls.model_fields.get(info.field_name)
    if field is not None and not _takes_booleans(field.annotation) and _holds_boolean(value):
        raise ValueError("a boolean is not a number here")
    return value


class ComponentConfig(BaseModel):
    """Base of every component's options: unknown keys are errors, not silently ignored, and neither
    is a boolean given for a number."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    _no_booleans = field_validator("*", mode="before")(classmethod(refuse_booleans_as_numbers))

    @classmethod
    def defaults_for(cls, hints: Mapping[str, Any]) -> dict[str, Any]:
        """Option values for the options the user leaves unset, taken from the solver hints of the
        embedding chosen (`Embedding.SOLVER_HINTS`): an Ipopt backend's linear solver for the
        formulation, say. A config takes only the hints it knows; by default none."""
        return {}


@dataclass(frozen=True)
class Availability:
    """Whether a component can run here, and if not, why (in words a user can act on)."""

    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def modules_available(*modules: str, hint: str = "") -> Availability:
    """Check importability without importing (keeps `list-plugins` fast and free of heavy imports)."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if not missing:
        return Availability(True)
    reason = "needs " + ", ".join(missing)
    return Availability(False, f"{reason}: {hint}" if hint else reason)


class Component:
    """Base of the five component kinds.

    `PROVIDES` and `REQUIRES` are capability tags; a combination is valid when every tag some
    component requires is provided by another one of the combination (see `assembly`).
    `REQUIRES_WITH` adds requirements that hold only when another tag is present, e.g. an
    embedding that needs external-function support from the backend only under direct transcription.
    """

    NAME: ClassVar[str] = ""
    DESCRIPTION: ClassVar[str] = ""
    Config: ClassVar[type[ComponentConfig]] = ComponentConfig
    PROVIDES: ClassVar[frozenset[str]] = frozenset()
    REQUIRES: ClassVar[frozenset[str]] = frozenset()
    REQUIRES_WITH: ClassVar[dict[str, frozenset[str]]] = {}

    @classmethod
    def requirements(cls, provided: set[str]) -> set[str]:
        """The tags this component needs in a combination that provides `provided`."""
        extra = [tags for when, tags in cls.REQUIRES_WITH.items() if when in provided]
        return set(cls.REQUIRES).union(*extra)

    @classmethod
    def refusal(cls, classes: dict[str, type[Component]]) -> str | None:
        """Why this component refuses the combination `classes` (kind -> class) beyond capability tags,
        decided from the classes alone (nothing built), or None. The assembler and `list-plugins
        --combinations` both use it, so a combination refused here is neither listed nor built."""
        return None

    def __init__(self, config: ComponentConfig | None = None):
        self.config = config if config is not None else self.Config()

    @classmethod
    def available(cls) -> Availability:
        return Availability(True)
