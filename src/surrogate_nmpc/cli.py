"""The `surrogate-nmpc` command. Library errors print as one line and exit with status 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import SurrogateNMPCError
from .surrogates.cli import add_subcommands as add_surrogate_subcommands

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


def _list_plugins(args) -> int:
    from .plugins import load_registry

    registry = load_registry()
    if args.combinations:
        return _list_combinations(registry, args.json)
    rows = []
    for kind, entry in registry.entries():
        availability = entry.availability()
        rows.append({"kind": kind, "name": entry.name, "origin": entry.origin,
                     "available": availability.ok, "reason": availability.reason})
    for failure in registry.failures:
        rows.append({"kind": "plugin", "name": failure.name, "origin": failure.origin,
                     "available": False, "reason": f"failed to load: {failure.error}"})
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


def _list_combinations(registry, as_json: bool) -> int:
    """Every valid combination of the registered components, and whether all its parts are available here."""
    from .assembly import compatible_combinations

    kinds = ("plant", "surrogate", "embedding", "backend", "transcriber")
    rows = []
    for combo in compatible_combinations(registry):
        entries = [registry.get(kind, name) for kind, name in zip(kinds, combo) if name is not None]
        missing = [f"{e.name}: {a.reason}" for e in entries for a in [e.availability()] if not a]
        rows.append({**dict(zip(kinds, combo)), "available": not missing, "reason": "; ".join(missing)})
    if as_json:
        print(json.dumps(rows, indent=2))
        return 0
    table = [[r[k] or "-" for k in kinds] + ["yes" if r["available"] else "no", r["reason"]] for r in rows]
    headers = [*kinds, "available", "reason"]
    widths = [max(len(h), *(len(str(row[i])) for row in table)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip())
    for row in table:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip())
    return 0


def _experiment_dict(args) -> dict:
    from .config import load_config_file

    data = load_config_file(args.config) if args.config else {}
    for kind in ("plant", "embedding", "backend", "transcriber", "surrogate"):
        name = getattr(args, kind)
        if name is None:
            continue
        current = data.get(kind)
        if isinstance(current, dict) and current.get("name") == name:
            continue
        data[kind] = {"name": name, "options": current.get("options", {})} if isinstance(current, dict) else name
    if args.steps is not None:
        data["steps"] = args.steps
    if "plant" not in data:
        raise SurrogateNMPCError("name a plant (e.g. `surrogate-nmpc run b1`) or give --config FILE.toml with a [plant] table")
    return data


def _default_out_dir(resolved) -> Path:
    parts = [resolved[kind]["name"] for kind in ("plant", "surrogate", "embedding", "backend", "transcriber") if resolved[kind]]
    return Path("runs") / "-".join(parts)


def _run(args) -> int:
    from .assembly import assemble
    from .config import experiment_config
    from .controller import ClosedLoop
    from .plugins import load_registry

    config = experiment_config(_experiment_dict(args))
    experiment = assemble(config, load_registry())
    out_dir = Path(args.out) if args.out else _default_out_dir(experiment.resolved)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    say(f"building {experiment.resolved['transcriber']['name']} / {experiment.resolved['embedding']['name']} "
        f"on {experiment.resolved['backend']['name']} for plant {experiment.plant.NAME} ...")
    loop = ClosedLoop(experiment)
    n_steps = experiment.resolved["steps"]
    say(f"built in {loop.build_time_s:.3f} s: {loop.problem.n_variables} variables, "
        f"{loop.problem.n_constraints} constraints; writing {out_dir}/")

    progress = None
    if not args.quiet:
        from tqdm import tqdm

        progress = tqdm(total=n_steps, unit="step", desc="closed loop", file=sys.stderr, dynamic_ncols=True)

    def on_step(step):
        if progress is not None:
            progress.set_postfix_str(f"{step.status} {step.solve_time_s * 1e3:.1f} ms y={[round(v, 4) for v in step.y]}")
            progress.update(1)

    try:
        summary = loop.run(out_dir, n_steps, on_step=on_step)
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
    return 0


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
    sub = parser.add_subparsers(dest="command", required=True)

    lp = sub.add_parser("list-plugins", help="list every registered component and whether it is available")
    lp.add_argument("--json", action="store_true", help="print a JSON list (kind, name, origin, available, reason)")
    lp.add_argument("--combinations", action="store_true", help="list every valid combination of components instead")
    lp.set_defaults(func=_list_plugins)

    rp = sub.add_parser("run", help="run one closed-loop NMPC experiment")
    rp.add_argument("plant", nargs="?", help="plant name, e.g. b1 or b2")
    rp.add_argument("--embedding", help="default: mechanistic")
    rp.add_argument("--backend", help="default: casadi-ipopt, or the first available backend that suits the other choices")
    rp.add_argument("--transcriber", help="default: direct")
    rp.add_argument("--surrogate", help="trained surrogate (for surrogate embeddings)")
    rp.add_argument("--steps", type=int, help="closed-loop steps (default: the benchmark's)")
    rp.add_argument("--out", help="output folder (default: runs/<combination>)")
    rp.add_argument("--config", help="TOML experiment file; command-line options override it")
    rp.add_argument("--quiet", action="store_true", help="no progress bar or summary table")
    rp.set_defaults(func=_run)
    add_surrogate_subcommands(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except SurrogateNMPCError as exc:
        print(f"surrogate-nmpc: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
