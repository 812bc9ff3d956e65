"""`surrogate-nmpc bench`: a benchmark matrix, each combination in its own process, and its report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ConfigError
from ..progress import add_verbosity, logger
from .exit_status import EXIT_INTERRUPTED
from .surrogate_options import add_surrogate_option, surrogate_option_values
from .write_rule import add_overwrite


def add_parser(sub) -> None:
    bp = sub.add_parser(
        "bench",
        help="run a benchmark matrix, each combination in its own process, and report it",
        epilog="example:\n  surrogate-nmpc bench b1 --steps 10 --only 'b1-mechanistic-*' --out bench-results/b1-short",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bp.add_argument(
        "matrix",
        help="built-in benchmark (b1, b2, b3), scaling sweep (scaling-b1, scaling-b2), a TOML matrix file "
        "(see docs/benchmarks.md), or a user's network (.onnx: every embedding on it, with --plant)",
    )
    bp.add_argument("--plant", help="with a .onnx network: the plant it steps (e.g. b1)")
    add_surrogate_option(bp, "with a .onnx network: an option of the onnx surrogate", "residual=true")
    bp.add_argument("--steps", type=int, help="closed-loop steps per combination (default: the benchmark's)")
    bp.add_argument(
        "--only",
        action="append",
        metavar="PATTERN",
        help="run only combinations whose id matches (shell pattern; repeatable)",
    )
    bp.add_argument(
        "--skip",
        action="append",
        metavar="PATTERN",
        help="leave out combinations whose id matches (repeatable)",
    )
    bp.add_argument("--out", help="output folder (default: bench-results/<matrix name>)")
    bp.add_argument(
        "--resume", action="store_true", help="skip finished combinations, continue interrupted ones"
    )
    add_overwrite(bp, "remove the results already in --out and run every combination afresh")
    bp.add_argument(
        "--time-limit",
        type=float,
        metavar="SECONDS",
        help="per combination, build included, more than 0; the steps done are kept",
    )
    bp.add_argument(
        "--memory-limit",
        type=float,
        metavar="MB",
        help="stop a combination whose resident memory passes this, more than 0 (default: 85%% of the machine's)",
    )
    bp.add_argument(
        "--jobs", type=int, default=1, help="combinations run at once (default 1: timings do not compete)"
    )
    bp.add_argument(
        "--executor",
        default="local",
        metavar="WHERE",
        help="local (this machine, --jobs at a time), dask:ADDRESS (the workers of a running Dask scheduler, "
        "one case per single-threaded worker) or dask-local:N (a Dask cluster of N workers started here); "
        "the dask ones need surrogate-nmpc[dask]",
    )
    bp.add_argument("--no-figures", action="store_true", help="tables only")
    bp.add_argument(
        "--html",
        action="store_true",
        help="also report.html: every table and figure on one self-contained page",
    )
    add_verbosity(bp, "no progress or table output; only warnings and errors on stderr")
    bp.set_defaults(func=bench)


def bench(args) -> int:
    from ..bench.matrix import expand, load_matrix, select
    from ..bench.report import write_report
    from ..bench.runner import run_bench
    from ..plugins import load_registry
    from ..status import CaseState

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be at least 1 (got {args.steps})")
    registry = load_registry()
    matrix = _network_matrix(args) if args.matrix.endswith(".onnx") else load_matrix(args.matrix)
    if not args.matrix.endswith(".onnx") and (args.plant or args.option):
        raise ConfigError("--plant and --option go with a .onnx network (bench NETWORK.onnx --plant NAME)")
    if args.steps is not None:
        matrix.steps = args.steps
    cases = select(expand(matrix, registry), args.only, args.skip)
    out_dir = Path(args.out or Path("bench-results") / matrix.name)
    try:
        outcomes = run_bench(
            cases,
            out_dir,
            registry,
            resume=args.resume,
            overwrite=args.overwrite,
            jobs=args.jobs,
            executor=args.executor,
            time_limit_s=args.time_limit,
            memory_limit_mb=args.memory_limit,
            progress=not args.quiet,
        )
    except KeyboardInterrupt:
        try:
            write_report(out_dir, figures=False, overwrite=True)
        except ConfigError:  # interrupted before any record was written: there is nothing to report
            pass
        print(f"interrupted: records so far are kept in {out_dir}/; continue with --resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    written = write_report(out_dir, figures=not args.no_figures, overwrite=True, html=args.html)
    if not args.quiet:
        print((out_dir / "table3.md").read_text(encoding="utf-8"))
    for note in written.get("missing", []):
        logger.warning(note)
    logger.info(f"written: {', '.join(str(p) for p in written['tables'] + written['figures'])}")
    bad = [o for o in outcomes.values() if CaseState(o["state"]).is_problem]
    return 1 if bad else 0


def _network_matrix(args):
    """The matrix of every embedding on the user's network `args.matrix` for `--plant`."""
    from ..bench.matrix import network_matrix

    if not args.plant:
        raise ConfigError(
            f"bench {args.matrix}: name the plant the network steps with --plant (e.g. --plant b1)"
        )
    return network_matrix(args.matrix, args.plant, surrogate_option_values(args))
