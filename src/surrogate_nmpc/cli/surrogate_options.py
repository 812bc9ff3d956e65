"""What the surrogate commands (`train`, `validate-surrogate`, `export`, and `bench`, `check-plugin`
for a surrogate's options) share: the plant, sampling and surrogate-option flags, and the plant and
surrogate they name, checked available."""

from __future__ import annotations

from ..errors import ConfigError, UnavailablePluginError
from ..process import component_torch_threads, set_torch_threads


def add_plant_options(parser) -> None:
    parser.add_argument(
        "--set",
        action="append",
        metavar="plant.options.NAME=VALUE",
        help="a plant option, as `run --set` takes it, e.g. --set plant.options.k=2 (repeatable; "
        "VALUE read as JSON where it parses, else a string)",
    )


def add_surrogate_option(parser, what: str, example: str) -> None:
    """`--option KEY=VALUE`, repeatable: an option of the surrogate `what` says, e.g. `example`."""
    parser.add_argument(
        "--option",
        action="append",
        metavar="KEY=VALUE",
        help=f"{what} (repeatable; VALUE read as TOML or JSON where it parses), e.g. --option {example}",
    )


def surrogate_option_values(args) -> dict:
    """The `--option KEY=VALUE` items of the command line as a dict."""
    from ..config import key_value

    return dict(key_value(item, "--option") for item in getattr(args, "option", None) or [])


def add_sampling_ranges(parser, samples: str) -> None:
    parser.add_argument(
        "--state-range",
        action="append",
        metavar="FIELD=LO,HI",
        help=f"draw the {samples} of every node of this state field from [LO, HI] instead of its state "
        "bounds (repeatable)",
    )
    parser.add_argument(
        "--input-range",
        action="append",
        metavar="INPUT=LO,HI",
        help=f"draw the {samples} of this input from [LO, HI] instead of its bounds (repeatable)",
    )
    parser.add_argument(
        "--ranges",
        metavar="FILE.toml",
        help="sampling ranges from a TOML file's [sampling.state] and [sampling.input] tables "
        "(NAME = [LO, HI]); --state-range and --input-range override it",
    )


def given_options(args, names) -> dict:
    return {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}


def plant_options(items: list[str] | None) -> dict:
    """The plant options of `--set plant.options.NAME=VALUE` items; any other key is a ConfigError."""
    from ..config import apply_settings

    data = apply_settings({}, items or [])
    others = sorted(set(data) - {"plant"}) + sorted(
        f"plant.{k}" for k in data.get("plant", {}) if k != "options"
    )
    if others:
        raise ConfigError(
            f"--set {others[0]}: this command takes plant options only (--set plant.options.NAME=VALUE)"
        )
    return data.get("plant", {}).get("options", {})


def _ranges(items: list[str] | None, flag: str) -> dict:
    """NAME=LO,HI items as {name: (lo, hi)}; anything else a one-line ConfigError naming the flag."""
    ranges = {}
    for item in items or []:
        name, sep, values = item.partition("=")
        parts = values.split(",")
        try:
            if not sep or not name or len(parts) != 2:
                raise ValueError
            ranges[name] = (float(parts[0]), float(parts[1]))
        except ValueError:
            raise ConfigError(f"{flag} {item!r}: write NAME=LO,HI, e.g. {flag} T=300,350") from None
    return ranges


def sampling_ranges(args) -> dict:
    """state_ranges and input_ranges from --ranges FILE, then --state-range / --input-range."""
    from ..config import load_config_file

    table = {}
    if args.ranges:
        table = load_config_file(args.ranges, "ranges file").get("sampling", {})
        unknown = sorted(set(table) - {"state", "input"}) if isinstance(table, dict) else ["(not a table)"]
        if unknown:
            raise ConfigError(
                f"{args.ranges}: [sampling] holds [sampling.state] and [sampling.input] tables only, not {unknown[0]}"
            )
    return {
        "state_ranges": {**table.get("state", {}), **_ranges(args.state_range, "--state-range")},
        "input_ranges": {**table.get("input", {}), **_ranges(args.input_range, "--input-range")},
    }


def components(args):
    """The plant (its options from --set) and the surrogate class named on the command line, checked available."""
    from ..config import validate_options
    from ..plugins import load_registry

    registry = load_registry()
    plant_entry, surrogate_entry = (
        registry.get("plant", args.plant),
        registry.get("surrogate", args.surrogate),
    )
    for kind, entry in (("plant", plant_entry), ("surrogate", surrogate_entry)):
        availability = entry.availability()
        if not availability:
            raise UnavailablePluginError(
                f"{kind} {entry.name!r} is not available here: {availability.reason}"
            )
    options = validate_options(plant_entry.cls.Config, plant_options(args.set), "plant.options")
    return plant_entry.cls(options), surrogate_entry.cls


def bound_surrogate(args):
    """The plant and the surrogate the command names, bound: its options from --model (and
    --allow-config-mismatch, --option KEY=VALUE where the command has them)."""
    from ..config import validate_options

    plant, cls = components(args)
    options = surrogate_option_values(args) | given_options(args, ("model", "allow_config_mismatch"))
    surrogate = cls(validate_options(cls.Config, options, "surrogate.options"))
    surrogate.bind(plant)
    set_torch_threads(component_torch_threads(surrogate))
    return plant, surrogate
