"""`surrogate-nmpc plot RUN_DIR [RUN_DIR ...] [--out DIR]`: PNGs of one or several runs."""

from __future__ import annotations

import argparse

from .write_rule import add_overwrite


def add_parser(sub) -> None:
    pp = sub.add_parser(
        "plot",
        help="draw a run's outputs with setpoints, inputs with bounds and solve times (several runs overlaid)",
        epilog="example: surrogate-nmpc plot runs/b1-a runs/b1-b --out figures/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    pp.add_argument("runs", nargs="+", metavar="RUN_DIR", help="folders written by `surrogate-nmpc run`")
    pp.add_argument(
        "--out", help="folder for the PNGs (default: the run's folder; required for several runs)"
    )
    add_overwrite(pp, "replace the PNGs already in the folder")
    pp.set_defaults(func=plot)


def plot(args) -> int:
    from ..plots import plot_runs

    written = plot_runs(args.runs, args.out, overwrite=args.overwrite)
    print(f"written: {', '.join(str(p) for p in written)}")
    return 0
