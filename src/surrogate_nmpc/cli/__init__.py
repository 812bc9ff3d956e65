"""The `surrogate-nmpc` command: the parser assembled from one module per command (each gives its
`add_parser(sub)` and the function its subcommand runs), and `main`, which prints a library error
as one line and exits with status 2."""

from __future__ import annotations

import argparse
import sys

from ..errors import ExistingOutputError, SurrogateNMPCError
from ..progress import add_verbosity, configure_logging
from ..safe_writes import is_disk_full
from ..version import __version__
from . import bench, check_plugin, export, list_plugins, plot, report, run, train, validate
from .exit_status import EXIT_ERROR, EXIT_INTERRUPTED

DESCRIPTION = "The `surrogate-nmpc` command. Library errors print as one line and exit with status 2."

#: in the order `--help` lists them
COMMANDS = (list_plugins, check_plugin, run, bench, report, plot, train, validate, export)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surrogate-nmpc", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_verbosity(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(-1 if args.quiet else 1 if args.verbose else 0)
    try:
        return args.func(args)
    except SurrogateNMPCError as exc:
        message = exc.cli_message() if isinstance(exc, ExistingOutputError) else str(exc)
        print(f"surrogate-nmpc: error: {message}", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except OSError as exc:  # a full disk met outside the library's writers (which say what they kept)
        if not is_disk_full(exc):
            raise
        where = f" writing {exc.filename}" if exc.filename else ""
        print(f"surrogate-nmpc: error: disk full{where} in `{args.command}`", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:  # Ctrl-C before a command's own handling starts (during a build, say)
        print("surrogate-nmpc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError:
        print(
            f"surrogate-nmpc: error: ran out of memory in `{args.command}`; try a smaller problem "
            "(shorter horizon, fewer nodes or samples) or a machine with more memory",
            file=sys.stderr,
        )
        return EXIT_ERROR
