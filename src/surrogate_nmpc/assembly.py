"""From a configuration to components that work together, refused up front if they cannot."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any, cast

from .config import ComponentChoice, ExperimentConfig, validate_options
from .errors import ConfigError, IncompatibleCombinationError, UnavailablePluginError
from .interfaces import KINDS, Component, Embedding, NLPBackend, Plant, Surrogate, Transcriber
from .process import component_torch_threads, set_torch_threads
from .registry import Registry

#: backends tried, in this order, when a configuration names none
PREFERRED_BACKENDS = ("casadi-ipopt", "pyomo-cyipopt", "pyomo-casadi", "scipy-slsqp")


def missing_capabilities(classes: dict[str, type[Component]]) -> dict[str, set[str]]:
    """For each component, the capability tags it requires that no component of the combination provides."""
    provided = set().union(*(c.PROVIDES for c in classes.values()))
    missing = {kind: c.requirements(provided) - provided for kind, c in classes.items()}
    return {kind: tags for kind, tags in missing.items() if tags}


def _unused_surrogate(classes: dict[str, type[Component]]) -> bool:
    provided = set().union(*(c.PROVIDES for c in classes.values()))
    return "surrogate" in classes and not any(
        "surrogate" in c.requirements(provided) for c in classes.values()
    )


def refusals(classes: dict[str, type[Component]]) -> list[str]:
    """What components say against the combination beyond capability tags (`Component.refusal`)."""
    return [reason for c in classes.values() if (reason := c.refusal(classes))]


def is_compatible(classes: dict[str, type[Component]]) -> bool:
    return not missing_capabilities(classes) and not _unused_surrogate(classes) and not refusals(classes)


def _describe(classes: dict[str, type[Component]]) -> str:
    return ", ".join(f"{kind} {classes[kind].NAME!r}" for kind in KINDS if kind in classes)


def check_compatible(registry: Registry, classes: dict[str, type[Component]]) -> None:
    """Raise IncompatibleCombinationError naming what is missing and what would work instead."""
    if is_compatible(classes):
        return
    problems = []
    for kind, tags in missing_capabilities(classes).items():
        problems.append(
            f"{kind} {classes[kind].NAME!r} needs {', '.join(sorted(tags))}, which nothing in the combination provides"
        )
    problems += refusals(classes)
    if _unused_surrogate(classes):
        problems.append(
            f"embedding {classes['embedding'].NAME!r} uses no surrogate, but surrogate {classes['surrogate'].NAME!r} was given"
        )
    alternatives = []
    for kind in ("embedding", "backend", "transcriber", "surrogate"):
        options = []
        for name in registry.names(kind):
            trial = {**classes, kind: registry.get(kind, name).cls}
            if is_compatible(trial):
                options.append(name)
        if (
            kind == "surrogate"
            and "surrogate" in classes
            and is_compatible({k: v for k, v in classes.items() if k != "surrogate"})
        ):
            options.append("(none)")
        if options and not (kind in classes and options == [classes[kind].NAME]):
            alternatives.append(f"{kind}: {', '.join(options)}")
    if not alternatives:  # no single change fixes it: try changing two components together
        pairs = []
        for kind_a, kind_b in itertools.combinations(("embedding", "backend", "transcriber"), 2):
            for a, b in itertools.product(registry.names(kind_a), registry.names(kind_b)):
                trial = {**classes, kind_a: registry.get(kind_a, a).cls, kind_b: registry.get(kind_b, b).cls}
                if is_compatible(trial):
                    pairs.append(f"{kind_a} {a} with {kind_b} {b}")
        if pairs:
            alternatives.append(", ".join(pairs))
    hint = f"; keeping the rest, compatible choices are — {'; '.join(alternatives)}" if alternatives else ""
    raise IncompatibleCombinationError(
        f"incompatible combination ({_describe(classes)}): {'; '.join(problems)}{hint}"
    )


def compatible_combinations(registry: Registry, plant: str | None = None):
    """Every valid (plant, surrogate, embedding, backend, transcriber) name tuple, surrogate None where unused."""
    plants = [plant] if plant else registry.names("plant")
    surrogates = [None, *registry.names("surrogate")]
    for p, s, e, b, t in itertools.product(
        plants,
        surrogates,
        registry.names("embedding"),
        registry.names("backend"),
        registry.names("transcriber"),
    ):
        classes = {
            "plant": registry.get("plant", p).cls,
            "embedding": registry.get("embedding", e).cls,
            "backend": registry.get("backend", b).cls,
            "transcriber": registry.get("transcriber", t).cls,
        }
        if s is not None:
            classes["surrogate"] = registry.get("surrogate", s).cls
        if is_compatible(classes):
            yield p, s, e, b, t


@dataclass
class Experiment:
    """Instantiated, mutually compatible components and the fully resolved configuration."""

    plant: Plant
    embedding: Embedding
    backend: NLPBackend
    transcriber: Transcriber
    surrogate: Surrogate | None
    config: ExperimentConfig
    resolved: dict[str, Any]
    #: "<kind>.options.<name>" -> the option's default, as the resolved configuration writes it: a run
    #: recorded before a component gained an option resumes when that option is at its default
    option_defaults: dict[str, Any] = field(default_factory=dict)


def option_defaults(components: dict[str, Any]) -> dict[str, Any]:
    """The default of every option of the components that has one, in the JSON form records use."""
    from pydantic import TypeAdapter

    defaults = {}
    for kind, component in components.items():
        for name, info in type(component).Config.model_fields.items():
            if info.is_required():
                continue
            try:
                value = TypeAdapter(info.annotation).dump_python(
                    info.get_default(call_default_factory=True), mode="json"
                )
            except Exception:  # a default pydantic cannot write as JSON: compared as recorded, never skipped
                continue
            defaults[f"{kind}.options.{name}"] = value
    return defaults


def default_backend(registry: Registry, entries: dict) -> str:
    """The first available backend (preferred ones first) that makes the other choices a valid combination."""
    names = [n for n in PREFERRED_BACKENDS if n in registry.components["backend"]]
    names += [n for n in registry.names("backend") if n not in names]
    classes = {kind: e.cls for kind, e in entries.items()}
    for name in names:
        entry = registry.get("backend", name)
        if is_compatible({**classes, "backend": entry.cls}) and entry.availability():
            return name
    return names[0] if names else "casadi-ipopt"  # nothing fits: let check_compatible explain why


#: transcribers tried, in this order, when a configuration names none
PREFERRED_TRANSCRIBERS = ("direct", "condensed", "shooting")


def default_transcriber(registry: Registry, entries: dict) -> str:
    """The first preferred transcriber that the surrogate needs (a horizon model: one whose inputs are
    the only variables); `direct` where none is needed or nothing fits (check_compatible says why)."""
    needed = entries["surrogate"].cls.REQUIRES
    provided = set().union(*(e.cls.PROVIDES for kind, e in entries.items() if kind != "transcriber"))
    for name in PREFERRED_TRANSCRIBERS:
        if name in registry.components["transcriber"]:
            if needed <= provided | registry.get("transcriber", name).cls.PROVIDES:
                return name
    return "direct"


def check_experiment(config: ExperimentConfig, registry: Registry) -> dict[str, tuple[Any, Any]]:
    """Everything `assemble` refuses, found without instantiating anything (no model loaded, no solver
    started): unknown names, bad options, an incompatible combination, an unavailable part.
    Returns kind -> (registry entry, validated options)."""
    choices = {kind: getattr(config, kind) for kind in KINDS if getattr(config, kind) is not None}
    entries = {kind: registry.get(kind, choice.name) for kind, choice in choices.items()}
    if "transcriber" not in config.model_fields_set and "surrogate" in entries:
        choices["transcriber"] = ComponentChoice(name=default_transcriber(registry, entries))
        entries["transcriber"] = registry.get("transcriber", choices["transcriber"].name)
    if "backend" not in choices:
        choices["backend"] = ComponentChoice(name=default_backend(registry, entries))
        entries["backend"] = registry.get("backend", choices["backend"].name)
    check_compatible(registry, {kind: e.cls for kind, e in entries.items()})
    checked = {}
    hints = cast(type[Embedding], entries["embedding"].cls).SOLVER_HINTS
    for kind in KINDS:
        if kind not in choices:
            continue
        entry = entries[kind]
        given = {**entry.cls.Config.defaults_for(hints), **choices[kind].options}  # the user's options win
        options = validate_options(entry.cls.Config, given, f"{kind}.options")
        availability = entry.availability()
        if not availability:
            raise UnavailablePluginError(
                f"{kind} {entry.name!r} is not available here: {availability.reason}"
            )
        checked[kind] = (entry, options)
    return checked


def with_instances(config: ExperimentConfig, instances: dict[str, Any]) -> ExperimentConfig:
    """The configuration naming the given component instances (e.g. a surrogate from `from_torch`), so that
    they are checked like any other choice; refused unless each is a component of its kind."""
    update = {}
    for kind, instance in instances.items():
        base = KINDS.get(kind)
        if base is None:
            raise ConfigError(f"unknown component kind {kind!r}; the kinds are {', '.join(KINDS)}")
        if not isinstance(instance, base):
            raise ConfigError(f"{kind}: expected a {base.__name__} instance, got {type(instance).__name__}")
        update[kind] = ComponentChoice(name=instance.NAME, options=instance.config.model_dump(mode="json"))
    return config.model_copy(update=update)


def assemble(
    config: ExperimentConfig, registry: Registry, instances: dict[str, Any] | None = None
) -> Experiment:
    """Validate every component's options, check the combination and availability, instantiate (or take
    the instance given for a kind, which must be of the registered class its NAME names)."""
    instances = instances or {}
    config = with_instances(config, instances)
    checked = check_experiment(config, registry)
    components: dict[str, Any] = {}
    resolved: dict[str, Any] = {}
    for kind in KINDS:
        if kind not in checked:
            resolved[kind] = None
            continue
        entry, options = checked[kind]
        if kind in instances and not isinstance(instances[kind], entry.cls):
            raise ConfigError(
                f"{kind}: the instance given is a {type(instances[kind]).__name__}, not the registered "
                f"{entry.name!r} ({entry.cls.__name__}) its NAME names"
            )
        components[kind] = instances[kind] if kind in instances else entry.cls(options)
        resolved[kind] = {
            "name": entry.name,
            "origin": entry.origin,
            "options": options.model_dump(mode="json"),
        }
    components["backend"].preflight()  # what its solver refuses of the options, before anything is built
    resolved["steps"] = config.steps or components["plant"].config.n_steps
    components["plant"].check_setpoint_schedule(resolved["steps"])
    resolved["fail_on_solve_error"] = config.fail_on_solve_error
    if "surrogate" in components:
        components["surrogate"].bind(components["plant"])
        resolved["surrogate"]["model"] = components["surrogate"].bound_model()
        set_torch_threads(component_torch_threads(components["surrogate"]))
    return Experiment(
        plant=components["plant"],
        embedding=components["embedding"],
        backend=components["backend"],
        transcriber=components["transcriber"],
        surrogate=components.get("surrogate"),
        config=config,
        resolved=resolved,
        option_defaults=option_defaults(components),
    )
