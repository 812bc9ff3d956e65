"""The `surrogate-nmpc` command. Library errors print as one line and exit with status 2."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import typing
from pathlib import Path

from .errors import ConfigError, ExistingOutputError, SurrogateNMPCError
from .interfaces import KINDS
from .progress import add_verbosity, configure_logging, logger
from .safe_writes import add_overwrite, is_disk_full
from .surrogates.cli import add_subcommands as add_surrogate_subcommands
from .version import __version__

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


def _list_plugins(args) -> int:
    from .plugins import load_registry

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
    from .errors import UnknownPluginError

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
    from .assembly import compatible_combinations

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


def _check_plugin(args) -> int:
    """Run `surrogate_nmpc.testing`'s checks on one installed component, a line per check as it ends;
    exit status 1 when one failed."""
    from .config import key_value
    from .errors import UnknownPluginError
    from .plugins import load_registry
    from .testing import component_checks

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
    options = dict(key_value(item, "--option") for item in args.option or [])
    checks = component_checks(
        kinds[0], args.name, registry, plant=args.plant, surrogate=args.surrogate, options=options
    )
    for check in checks:
        with contextlib.redirect_stdout(sys.stderr):  # what solvers print stays out of the check lines
            result = check.run()
        failed = failed or result.passed is False
        print(result.line, flush=True)
    return 1 if failed else 0


def _refuse_double_settings(args) -> None:
    """A key set both by its own flag (`--steps 3`) and by `--set` (`--set steps=5`) is refused: which of
    the two would win is not something to guess."""
    from .config import key_value

    flags = {
        "steps": ("--steps", args.steps),
        "surrogate.options.model": ("--surrogate-model", args.surrogate_model),
    }
    for kind in KINDS:
        flags[kind] = flags[f"{kind}.name"] = (f"--{kind.replace('_', '-')}", getattr(args, kind))
    for item in args.set or []:
        key, _ = key_value(item, "--set")
        flag, value = flags.get(key, (None, None))
        if value is not None:
            raise ConfigError(f"{flag} {value} and --set {item} both set {key}: give one of them")


def _experiment_dict(args) -> dict:
    from .config import apply_settings, load_config_file

    _refuse_double_settings(args)
    data = load_config_file(args.config) if args.config else {}
    for kind in KINDS:
        name = getattr(args, kind)
        if name is None:
            continue
        current = data.get(kind)
        if isinstance(current, dict) and current.get("name") == name:
            continue
        if isinstance(current, dict) and current.get("options"):  # options of another component
            logger.info(
                f"--{kind.replace('_', '-')} {name} replaces the file's {kind} {current.get('name')!r}; "
                f"its options are dropped ({', '.join(sorted(current['options']))})"
            )
        data[kind] = name
    if args.steps is not None:
        data["steps"] = args.steps
    if args.surrogate_model is not None:
        if "surrogate" not in data:
            raise ConfigError("--surrogate-model needs a surrogate: name one with --surrogate (e.g. pinn)")
        apply_settings(data, [f"surrogate.options.model={json.dumps(args.surrogate_model)}"])
    apply_settings(data, args.set or [])
    if "plant" not in data:
        raise ConfigError(
            "name a plant (e.g. `surrogate-nmpc run b1`) or give --config FILE.toml with a [plant] table"
        )
    _name_defaults(data)
    return data


def _name_defaults(data: dict) -> None:
    """Options set for a component not named (`--set backend.options.tol=1e-6` alone) go to the one
    used by default: the embedding's and transcriber's defaults, the backend `run` would choose."""
    from .config import ExperimentConfig

    for kind in ("embedding", "transcriber"):
        table = data.get(kind)
        if isinstance(table, dict) and "name" not in table:
            table["name"] = ExperimentConfig.model_fields[kind].default.name
    backend = data.get("backend")
    if isinstance(backend, dict) and "name" not in backend:
        from .assembly import default_backend
        from .config import experiment_config
        from .plugins import load_registry

        registry = load_registry()
        others = experiment_config({k: v for k, v in data.items() if k != "backend"})
        entries = {
            kind: registry.get(kind, choice.name)
            for kind in KINDS
            if kind != "backend" and (choice := getattr(others, kind)) is not None
        }
        backend["name"] = default_backend(registry, entries)
        logger.debug(f"backend options without a backend name: they go to {backend['name']!r}")


def _default_out_dir(resolved) -> Path:
    parts = [resolved[kind]["name"] for kind in KINDS if resolved[kind]]
    return Path("runs") / "-".join(parts)


def _run(args) -> int:
    from .assembly import assemble
    from .config import experiment_config
    from .controller import ClosedLoop
    from .errors import ProblemTooLargeError
    from .output_lock import OutputLock
    from .paths import check_writable_dir
    from .plots import PLOT_FILES
    from .plugins import load_registry
    from .results import prepare_run_folder, record_build_failure

    config = experiment_config(_experiment_dict(args))
    experiment = assemble(config, load_registry())
    out_dir = check_writable_dir(args.out or _default_out_dir(experiment.resolved), "--out")
    say = logger.info
    with OutputLock(out_dir, "run folder"):  # held from these checks to the last record
        done = len(
            prepare_run_folder(
                out_dir,
                experiment.resolved,
                resume=args.resume,
                overwrite=args.overwrite,
                defaults=experiment.option_defaults,
                also_writes=PLOT_FILES if getattr(args, "plot", False) else (),
            )
        )
        say(
            f"building {experiment.resolved['transcriber']['name']} / {experiment.resolved['embedding']['name']} "
            f"on {experiment.resolved['backend']['name']} for plant {experiment.plant.NAME} ..."
        )
        try:
            loop = ClosedLoop(experiment)
        except ProblemTooLargeError as exc:  # refused or out of memory: the folder says so too
            record_build_failure(out_dir, getattr(exc, "summary", None))
            raise
        n_steps = experiment.resolved["steps"]
        say(
            f"built in {loop.build_time_s:.3f} s: {loop.problem.n_variables} variables, "
            f"{loop.problem.n_constraints} constraints; writing {out_dir}/"
        )

        progress = None
        if not args.quiet:
            from .progress import progress_bar

            progress = progress_bar(total=n_steps, unit="step", desc="closed loop", dynamic_ncols=True)

        def on_step(step):
            if progress is not None:
                progress.set_postfix_str(
                    f"{step.status} {step.solve_time_s * 1e3:.1f} ms y={[round(v, 4) for v in step.y]}"
                )
                progress.update(1)

        if done:
            say(f"resuming after the {done} steps recorded in {out_dir}/")
            if progress is not None:
                progress.update(min(done, n_steps))
        try:
            summary = loop.run(
                out_dir, n_steps, on_step=on_step, resume=args.resume, overwrite=args.overwrite
            )
        except KeyboardInterrupt:
            if progress is not None:
                progress.close()
            print(f"interrupted: the steps so far are kept in {out_dir}/", file=sys.stderr)
            return EXIT_INTERRUPTED
        finally:
            if progress is not None:
                progress.close()
    if not args.quiet:
        _print_summary(summary, out_dir)
    if getattr(args, "plot", False):
        from .plots import plot_runs

        say(f"figures: {', '.join(str(p) for p in plot_runs([out_dir], overwrite=True))}")
    return 0


def _bench(args) -> int:
    from .bench.matrix import expand, load_matrix, select
    from .bench.report import write_report
    from .bench.runner import run_bench
    from .plugins import load_registry
    from .status import CaseState

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be at least 1 (got {args.steps})")
    registry = load_registry()
    matrix = load_matrix(args.matrix)
    if args.steps is not None:
        matrix.steps = args.steps
    cases = select(expand(matrix, registry), args.only, args.skip)
    out_dir = Path(args.out or Path("bench") / matrix.name)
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
    written = write_report(out_dir, figures=not args.no_figures, overwrite=True)
    if not args.quiet:
        print((out_dir / "table3.md").read_text(encoding="utf-8"))
    for note in written.get("missing", []):
        logger.warning(note)
    logger.info(f"written: {', '.join(str(p) for p in written['tables'] + written['figures'])}")
    bad = [o for o in outcomes.values() if CaseState(o["state"]).is_problem]
    return 1 if bad else 0


def _report(args) -> int:
    from .bench.report import write_report

    written = write_report(args.dir, figures=not args.no_figures, overwrite=args.overwrite)
    for note in written.get("missing", []):
        logger.warning(note)
    print(f"written: {', '.join(str(p) for p in written['tables'] + written['figures'])}")
    return 0


def _add_plot_subcommand(sub) -> None:
    """`surrogate-nmpc plot RUN_DIR [RUN_DIR ...] [--out DIR]`: PNGs of one or several runs."""

    def plot(args) -> int:
        from .plots import plot_runs

        written = plot_runs(args.runs, args.out, overwrite=args.overwrite)
        print(f"written: {', '.join(str(p) for p in written)}")
        return 0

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


def _print_summary(summary: dict, out_dir: Path) -> None:
    rows = [
        ("steps", f"{summary['n_steps']} ({summary['n_failed']} failed)"),
        ("variables / constraints", f"{summary['n_variables']} / {summary['n_constraints']}"),
        ("build time", f"{summary['build_time_s']:.3f} s"),
        ("first solve", f"{summary['solve_time_first_s']:.4f} s"),
        ("average solve (after first)", f"{summary['solve_time_avg_s']:.4f} s"),
        ("median solve (after first)", f"{summary['solve_time_median_s']:.4f} s"),
        ("iterations per solve", f"{summary['iterations_avg']:.1f}"),
        *((f"ISE {name}", f"{value:.4g}") for name, value in summary["ise"].items()),
        ("records", f"{out_dir / 'steps.jsonl'}, {out_dir / 'summary.json'}"),
    ]
    width = max(len(r[0]) for r in rows)
    for label, value in rows:
        print(f"{label.ljust(width)}  {value}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surrogate-nmpc", description=__doc__)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_verbosity(parser)
    sub = parser.add_subparsers(dest="command", required=True)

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
    lp.set_defaults(func=_list_plugins)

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
    cp.add_argument(
        "--option",
        action="append",
        metavar="KEY=VALUE",
        help="an option of the surrogate checked (repeatable; VALUE read as TOML or JSON where it parses), "
        "e.g. --option model=net.onnx",
    )
    cp.set_defaults(func=_check_plugin)

    rp = sub.add_parser(
        "run",
        help="run one closed-loop NMPC experiment",
        epilog="example:\n  surrogate-nmpc run b1 --surrogate pinn --embedding efe --steps 20 "
        "--set backend.options.tol=1e-6",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rp.add_argument("plant", nargs="?", help="plant name, e.g. b1 or b2")
    rp.add_argument("--embedding", help="default: mechanistic")
    rp.add_argument(
        "--backend", help="default: casadi-ipopt, or the first available backend that suits the other choices"
    )
    rp.add_argument("--transcriber", help="default: direct")
    rp.add_argument("--surrogate", help="trained surrogate (for surrogate embeddings)")
    rp.add_argument(
        "--surrogate-model",
        metavar="PATH",
        help="the surrogate's model file, for a one-off model (the surrogate option `model`)",
    )
    rp.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="an option by its dotted key in the experiment file, e.g. --set backend.options.tol=1e-6 "
        '(repeatable; VALUE read as a TOML value (1e-6, true, [1, 2], "text") where it parses, '
        "else as JSON, else as a string; applied after --config and the component flags)",
    )
    rp.add_argument("--steps", type=int, help="closed-loop steps (default: the benchmark's)")
    rp.add_argument("--out", help="output folder (default: runs/<combination>)")
    rp.add_argument("--config", help="TOML experiment file; command-line options override it")
    add_verbosity(rp, "no progress or summary table; only warnings and errors on stderr")
    rp.add_argument(
        "--resume",
        action="store_true",
        help="continue the run recorded in --out after its last completed step (same configuration only)",
    )
    add_overwrite(
        rp, "replace the run recorded in --out (it is kept until the new run records its first step)"
    )
    rp.add_argument(
        "--plot", action="store_true", help="draw the run's figures into --out at the end (as `plot`)"
    )
    rp.set_defaults(func=_run)

    bp = sub.add_parser(
        "bench",
        help="run a benchmark matrix, each combination in its own process, and report it",
        epilog="example:\n  surrogate-nmpc bench b1 --steps 10 --only 'b1-mechanistic-*' --out bench/b1-short",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bp.add_argument(
        "matrix",
        help="built-in benchmark (b1, b2, b3), scaling sweep (scaling-b1, scaling-b2) or a TOML matrix file (see docs/benchmarks.md)",
    )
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
    bp.add_argument("--out", help="output folder (default: bench/<matrix name>)")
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
    add_verbosity(bp, "no progress or table output; only warnings and errors on stderr")
    bp.set_defaults(func=_bench)

    rep = sub.add_parser(
        "report",
        help="rebuild a bench's tables and figures from its records",
        epilog="example:\n  surrogate-nmpc report bench/b1 --no-figures",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rep.add_argument("dir", help="a folder written by `surrogate-nmpc bench`")
    rep.add_argument("--no-figures", action="store_true", help="tables only")
    add_overwrite(rep, "replace the tables and figures already in the folder")
    rep.set_defaults(func=_report)
    _add_plot_subcommand(sub)
    add_surrogate_subcommands(sub)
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
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
