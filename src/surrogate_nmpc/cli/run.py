"""`surrogate-nmpc run`: one closed-loop experiment from a plant's name, flags, `--set` and a TOML file."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import ConfigError
from ..interfaces import KINDS
from ..progress import add_verbosity, logger
from .exit_status import EXIT_INTERRUPTED
from .write_rule import add_overwrite


def add_parser(sub) -> None:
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
    rp.set_defaults(func=run)


def _refuse_double_settings(args) -> None:
    """A key set both by its own flag (`--steps 3`) and by `--set` (`--set steps=5`) is refused: which of
    the two would win is not something to guess."""
    from ..config import key_value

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


def experiment_dict(args) -> dict:
    from ..config import apply_settings, load_config_file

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
    from ..config import ExperimentConfig

    for kind in ("embedding", "transcriber"):
        table = data.get(kind)
        if isinstance(table, dict) and "name" not in table:
            table["name"] = ExperimentConfig.model_fields[kind].default.name
    backend = data.get("backend")
    if isinstance(backend, dict) and "name" not in backend:
        from ..assembly import default_backend
        from ..config import experiment_config
        from ..plugins import load_registry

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


def run(args) -> int:
    from ..assembly import assemble
    from ..config import experiment_config
    from ..controller import build_into
    from ..interrupts import interrupt_on_signals
    from ..output_lock import OutputLock
    from ..paths import check_writable_dir
    from ..plots import PLOT_FILES
    from ..plugins import load_registry
    from ..records.run_folder import prepare_run_folder

    config = experiment_config(experiment_dict(args))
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
        with interrupt_on_signals():  # a Ctrl-C or SIGTERM while building, where SIGINT was ignored too
            loop = build_into(experiment, out_dir)  # refused or out of memory: the folder says so too
        n_steps = experiment.resolved["steps"]
        say(
            f"built in {loop.build_time_s:.3f} s: {loop.problem.n_variables} variables, "
            f"{loop.problem.n_constraints} constraints; writing {out_dir}/"
        )

        progress = None
        if not args.quiet:
            from ..progress import progress_bar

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
        from ..plots import plot_runs

        say(f"figures: {', '.join(str(p) for p in plot_runs([out_dir], overwrite=True))}")
    if summary["n_failed"]:  # the last line, quiet or not: the loop ran, its solves did not all succeed
        print(f"{summary['completed']}, but {summary['failure']}", file=sys.stderr)
    return 1 if summary["n_steps"] and summary["n_failed"] == summary["n_steps"] else 0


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
