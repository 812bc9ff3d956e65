"""`surrogate-nmpc list-plugins`: every registered component, a component's options, or every
combination the assembler accepts, and whether each is available here."""

from __future__ import annotations

import argparse
import json
import typing

from ..interfaces import KINDS


def add_parser(sub) -> None:
    lp = sub.add_parser(
        "list-plugins",
        help="list every registered component and whether it is available",
        epilog="example:\n  surrogate-nmpc list-plugins --options casadi-ipopt",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    lp.add_argument(
        "--json", action="store_true", help="print a JSON list (kind, name, origin, available, reason)"
    )
    lp.add_argument(
        "--combinations",
        action="store_true",
        help="list every combination the assembler accepts instead, and whether it can run here",
    )
    lp.add_argument(
        "--options",
        metavar="NAME",
        help="show the options of component NAME instead: type, default and description",
    )
    lp.set_defaults(func=list_plugins)


def list_plugins(args) -> int:
    from ..plugins import load_registry

    registry = load_registry()
    if args.options:
        return _list_options(registry, args.options, args.json)
    if args.combinations:
        return _list_combinations(registry, args.json)
    rows = []
    for kind, entry in registry.entries():
        availability = entry.availability()
        rows.append(
            {
                "kind": kind,
                "name": entry.name,
                "origin": entry.origin,
                "available": availability.ok,
                "reason": availability.reason,
            }
        )
    for label, problems in (("broken", registry.failures), ("warning", registry.warnings)):
        rows += [
            {
                "kind": "plugin",
                "name": p.name,
                "origin": p.origin,
                "available": label == "warning",
                "reason": f"{label}: {p.error}",
            }
            for p in problems
        ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    headers = ("kind", "name", "origin", "available", "reason")
    table = [[str(r[h]) if h != "available" else ("yes" if r[h] else "no") for h in headers] for r in rows]
    widths = [max(len(h), *(len(row[i]) for row in table)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip())
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    return 0


def _option_rows(config_cls) -> list[dict]:
    """A component's options from its pydantic Config: name, type, default (JSON-ready) and description."""
    from pydantic_core import PydanticUndefined

    rows = []
    for name, field in config_cls.model_fields.items():
        if field.default is not PydanticUndefined:
            default = field.default
        elif field.default_factory is not None:
            default = field.default_factory()
        else:
            default = "(required)"
        annotation = field.annotation
        kind = getattr(annotation, "__name__", None) if isinstance(annotation, type) else None
        if typing.get_origin(annotation) is typing.Literal:
            kind = "one of " + ", ".join(str(a) for a in typing.get_args(annotation))
        rows.append(
            {
                "option": name,
                "type": kind or str(annotation).replace("typing.", ""),
                "default": json.loads(json.dumps(default, default=str)),
                "description": field.description or "",
            }
        )
    return rows


def _list_options(registry, name: str, as_json: bool) -> int:
    """The options of every component named `name` (a name may be taken in several kinds)."""
    from ..errors import UnknownPluginError

    found = [(kind, registry.components[kind][name]) for kind in KINDS if name in registry.components[kind]]
    if not found:
        raise UnknownPluginError(f"no component is named {name!r} (see `surrogate-nmpc list-plugins`)")
    described = [
        {"kind": kind, "name": name, "description": e.cls.DESCRIPTION, "options": _option_rows(e.cls.Config)}
        for kind, e in found
    ]
    if as_json:
        print(json.dumps(described, indent=2))
        return 0
    for item in described:
        print(f"{item['kind']} {item['name']}: {item['description']}".rstrip(": "))
        rows = [[o["option"], o["type"], json.dumps(o["default"]), o["description"]] for o in item["options"]]
        if not rows:
            print("  (no options)")
            continue
        headers = ("option", "type", "default", "description")
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
        print("  " + "  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip())
        for row in rows:
            print("  " + "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    return 0


def _list_combinations(registry, as_json: bool) -> int:
    """Every combination the assembler accepts (capability tags and components' refusals, the same
    rule as `build`), and whether it can run here: all its parts available, and a model for the plant
    where a surrogate needs one (a shipped model, else it is unavailable until one is trained)."""
    from ..assembly import compatible_combinations

    rows = []
    for combo in compatible_combinations(registry):
        entries = [registry.get(kind, name) for kind, name in zip(KINDS, combo) if name is not None]
        missing = [f"{e.name}: {a.reason}" for e in entries for a in [e.availability()] if not a]
        choice = dict(zip(KINDS, combo))
        if choice.get("surrogate") is not None:
            model = registry.get("surrogate", choice["surrogate"]).cls.model_for(
                registry.get("plant", choice["plant"]).cls
            )
            if not model:
                missing.append(f"{choice['surrogate']}: {model.reason}")
        rows.append({**dict(zip(KINDS, combo)), "available": not missing, "reason": "; ".join(missing)})
    if as_json:
        print(json.dumps(rows, indent=2))
        return 0
    table = [[r[k] or "-" for k in KINDS] + ["yes" if r["available"] else "no", r["reason"]] for r in rows]
    headers = [*KINDS, "available", "reason"]
    widths = [max(len(h), *(len(str(row[i])) for row in table)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip())
    for row in table:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip())
    return 0
