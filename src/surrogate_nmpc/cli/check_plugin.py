"""`surrogate-nmpc check-plugin`: the checks every component of its kind must pass, on an installed one."""

from __future__ import annotations

import argparse
import contextlib
import sys

from ..errors import ConfigError
from ..interfaces import KINDS
from .surrogate_options import add_surrogate_option, surrogate_option_values


def add_parser(sub) -> None:
    cp = sub.add_parser(
        "check-plugin",
        help="run the checks every component of its kind must pass on an installed one",
        epilog="example:\n  surrogate-nmpc check-plugin cstr-cascade --kind plant",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cp.add_argument("name", help="the component's name, as list-plugins shows it")
    cp.add_argument("--kind", choices=list(KINDS), help="needed only when the name is taken in several kinds")
    cp.add_argument(
        "--plant",
        help="check a surrogate on this plant only, an embedding, backend or transcriber in a combination with it",
    )
    cp.add_argument(
        "--surrogate", help="check an embedding, backend or transcriber in a combination with this surrogate"
    )
    add_surrogate_option(cp, "an option of the surrogate checked", "model=net.onnx")
    cp.set_defaults(func=check_plugin)


def check_plugin(args) -> int:
    """Run `surrogate_nmpc.testing`'s checks on one installed component, a line per check as it ends;
    exit status 1 when one failed."""
    from ..errors import UnknownPluginError
    from ..plugins import load_registry
    from ..testing import component_checks

    registry = load_registry()
    kinds = [args.kind] if args.kind else [k for k in KINDS if args.name in registry.components[k]]
    if not kinds:
        broken = (
            f"; plugins that failed to load: {', '.join(f.name for f in registry.failures)}"
            if registry.failures
            else ""
        )
        raise UnknownPluginError(
            f"no component is named {args.name!r} (see `surrogate-nmpc list-plugins`){broken}"
        )
    if len(kinds) > 1:
        raise ConfigError(
            f"{args.name!r} is the name of components of several kinds ({', '.join(kinds)}): choose one with --kind"
        )
    failed = False
    options = surrogate_option_values(args)
    checks = component_checks(
        kinds[0], args.name, registry, plant=args.plant, surrogate=args.surrogate, options=options
    )
    for check in checks:
        with contextlib.redirect_stdout(sys.stderr):  # what solvers print stays out of the check lines
            result = check.run()
        failed = failed or result.passed is False
        print(result.line, flush=True)
    return 1 if failed else 0
