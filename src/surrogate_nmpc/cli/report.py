"""`surrogate-nmpc report`: a bench's tables and figures rebuilt from its records."""

from __future__ import annotations

import argparse

from ..progress import logger
from .write_rule import add_overwrite


def add_parser(sub) -> None:
    rep = sub.add_parser(
        "report",
        help="rebuild a bench's tables and figures from its records",
        epilog="example:\n  surrogate-nmpc report bench-results/b1 --no-figures",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rep.add_argument("dir", help="a folder written by `surrogate-nmpc bench`")
    rep.add_argument("--no-figures", action="store_true", help="tables only")
    rep.add_argument(
        "--html",
        action="store_true",
        help="also report.html: every table and figure on one self-contained page",
    )
    add_overwrite(rep, "replace the tables and figures already in the folder")
    rep.set_defaults(func=report)


def report(args) -> int:
    from ..bench.report import write_report

    written = write_report(args.dir, figures=not args.no_figures, overwrite=args.overwrite, html=args.html)
    for note in written.get("missing", []):
        logger.warning(note)
    print(f"written: {', '.join(str(p) for p in written['tables'] + written['figures'])}")
    return 0
