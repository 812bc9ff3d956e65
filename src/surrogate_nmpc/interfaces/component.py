"""What every pluggable component has: a name, a pydantic config, an availability check and capabilities."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import ClassVar

from pydantic import BaseModel, ConfigDict


class ComponentConfig(BaseModel):
    """Base of every component's options: unknown keys are errors, not silently ignored."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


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

    KIND: ClassVar[str] = ""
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

    def __init__(self, config: ComponentConfig | None = None):
        self.config = config if config is not None else self.Config()

    @classmethod
    def available(cls) -> Availability:
        return Availability(True)
