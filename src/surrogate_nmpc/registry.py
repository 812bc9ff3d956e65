"""Component classes collected from every plugin, keyed by kind and name."""

from __future__ import annotations

from dataclasses import dataclass, field

from .errors import PluginRegistrationError, UnknownPluginError
from .interfaces import KINDS, Availability, Component


@dataclass(frozen=True)
class Entry:
    cls: type[Component]
    origin: str  # "builtin" or "<distribution> <version>"

    @property
    def name(self) -> str:
        return self.cls.NAME

    def availability(self) -> Availability:
        try:
            return self.cls.available()
        except (Exception, SystemExit) as exc:  # a plugin's own check must not break the listing
            return Availability(False, f"availability check failed: {exc!r}")


@dataclass(frozen=True)
class PluginFailure:
    """A plugin (or one of its classes) that could not be used, or a warning about it; `error` is one line."""

    name: str
    origin: str
    error: str


@dataclass
class Registry:
    components: dict[str, dict[str, Entry]] = field(default_factory=lambda: {k: {} for k in KINDS})
    failures: list[PluginFailure] = field(default_factory=list)
    warnings: list[PluginFailure] = field(default_factory=list)

    def add(self, kind: str, cls: type[Component], origin: str) -> None:
        base = KINDS[kind]
        if not (isinstance(cls, type) and issubclass(cls, base)):
            raise PluginRegistrationError(
                f"{origin} registered {cls!r} as a {kind}, but it is not a {base.__name__} subclass"
            )
        if not (isinstance(cls.NAME, str) and cls.NAME):
            raise PluginRegistrationError(
                f"{origin} registered {cls.__qualname__} as a {kind} without a NAME"
            )
        if not (isinstance(cls.Config, type) and issubclass(cls.Config, base.Config)):
            raise PluginRegistrationError(
                f"{origin} registered {cls.__qualname__} as a {kind} without a Config ({base.Config.__name__} subclass)"
            )
        known = self.components[kind].get(cls.NAME)
        if known is not None and known.cls is not cls:
            raise PluginRegistrationError(
                f"two {kind}s are named {cls.NAME!r}: {known.cls.__module__}.{known.cls.__qualname__} "
                f"({known.origin}) and {cls.__module__}.{cls.__qualname__} ({origin}); the first is kept"
            )
        self.components[kind][cls.NAME] = Entry(cls, origin)

    def names(self, kind: str) -> list[str]:
        return sorted(self.components[kind])

    def get(self, kind: str, name: str) -> Entry:
        try:
            return self.components[kind][name]
        except KeyError:
            known = ", ".join(self.names(kind)) or "none"
            raise UnknownPluginError(f"unknown {kind} {name!r}; known {kind}s: {known}") from None

    def entries(self):
        for kind in KINDS:
            for name in self.names(kind):
                yield kind, self.components[kind][name]
