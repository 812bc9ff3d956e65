"""Ipopt's linear solver and MUMPS ordering, compared on each formulation's own problem.

Run on demand: `python benchmarks/bench_linear_solvers.py [--cases ID ...] [--repeats N] [--steps N]`.
Each case is built once; the same compiled problem then runs `--steps` closed-loop steps under every
linear-solver setting this Ipopt takes, the settings interleaved over `--repeats` repetitions (each
starting one setting later) so machine noise hits all alike; medians. Ratios are to MUMPS with its
automatic ordering (the library's default before the tuned defaults); `*` marks the case's default now. Each
setting first solves once untimed with MUMPS's report on, which gives the ordering MUMPS really used
(an ordering not compiled into this MUMPS falls back to another). Cases whose backend, embedding or
surrogate this installation lacks are skipped, so new backends (`pyomo-casadi`) and formulations join
by adding a line to CASES.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import tempfile

from surrogate_nmpc.backends.ipopt_options import SPRAL_ENVIRONMENT  # imports neither casadi nor torch

# SPRAL reads these when the process starts its OpenMP runtime (casadi's Ipopt, torch): set them first
for _name, _value in SPRAL_ENVIRONMENT.items():
    os.environ.setdefault(_name, _value)

#: case id -> configuration; a case this installation cannot build is skipped
CASES = {
    "b1-mechanistic-casadi-ipopt": {"plant": "b1", "backend": "casadi-ipopt"},
    "b1-mechanistic-pyomo-cyipopt": {"plant": "b1", "backend": "pyomo-cyipopt"},
    **{
        f"b1-{s}-{e}-{b}": {"plant": "b1", "surrogate": s, "embedding": e, "backend": b}
        for s in ("pinn", "picnn")
        for e in ("ece-fs", "ece-rs", "efe")
        for b in ("casadi-ipopt", "pyomo-casadi", "pyomo-cyipopt")
    },
    # Benchmark 3: minutes per EFE solve on 2 cores; ECE-FS needs about 14 GB and 400 s per solve
    **{
        f"b3-picnn-{e}-{b}": {"plant": "b3", "surrogate": "picnn", "embedding": e, "backend": b}
        for e in ("efe", "ece-fs")
        for b in ("casadi-ipopt", "pyomo-casadi", "pyomo-cyipopt")
    },
}

#: the cases run when none are named: B1's Table 3 formulations, cheapest first
DEFAULT_CASES = [
    "b1-mechanistic-casadi-ipopt",
    "b1-pinn-efe-casadi-ipopt",
    "b1-pinn-efe-pyomo-cyipopt",
    "b1-pinn-ece-rs-casadi-ipopt",
    "b1-pinn-ece-rs-pyomo-casadi",
    "b1-pinn-ece-rs-pyomo-cyipopt",
    "b1-pinn-ece-fs-casadi-ipopt",
    "b1-pinn-ece-fs-pyomo-casadi",
    "b1-pinn-ece-fs-pyomo-cyipopt",
    "b1-picnn-ece-fs-casadi-ipopt",
    "b1-picnn-ece-fs-pyomo-casadi",
    "b1-picnn-ece-fs-pyomo-cyipopt",
]

#: setting label -> IpoptConfig fields; the reference (ratio 1) comes first
SETTINGS = {
    "mumps auto": {"linear_solver": "mumps", "mumps_ordering": "auto"},
    "mumps amd": {"linear_solver": "mumps", "mumps_ordering": "amd"},
    "mumps amf": {"linear_solver": "mumps", "mumps_ordering": "amf"},
    "mumps qamd": {"linear_solver": "mumps", "mumps_ordering": "qamd"},
    "mumps metis": {"linear_solver": "mumps", "mumps_ordering": "metis"},
    "spral": {"linear_solver": "spral"},
}

#: MUMPS ICNTL(7) codes, as its report names the ordering it used
ORDERING_NAMES = {0: "amd", 2: "amf", 3: "scotch", 4: "pord", 5: "metis", 6: "qamd"}


def buildable(registry, config) -> str | None:
    """Why this installation cannot build `config` (None: it can)."""
    from surrogate_nmpc.assembly import check_experiment
    from surrogate_nmpc.config import ExperimentConfig

    try:
        check_experiment(ExperimentConfig.model_validate(config), registry)
    except Exception as exc:  # unknown backend, incompatible combination, unavailable part
        return str(exc).splitlines()[0]
    return None


def flush_fortran_output() -> None:
    """Write out what MUMPS's Fortran runtime still buffers, so its report lands in the capture."""
    import ctypes

    for path in {line.split()[-1] for line in open("/proc/self/maps") if "libgfortran" in line}:
        library = ctypes.CDLL(path)
        if hasattr(library, "_gfortran_flush_i4"):
            library._gfortran_flush_i4(ctypes.byref(ctypes.c_int(6)))


def effective_solver(nlp, loop, config) -> str:
    """Solve once untimed with MUMPS's report on; the linear solver and ordering that really ran.
    Leaves `nlp` solving with `config`."""
    from surrogate_nmpc.backends.ipopt_options import captured_stdout

    if config.linear_solver != "mumps":
        nlp.set_ipopt_config(config)
        return config.linear_solver
    nlp.set_ipopt_config(config.model_copy(update={"options": {**config.options, "mumps_print_level": 2}}))
    x0, u0 = loop.plant.initial_state(), loop.plant.initial_input()
    with captured_stdout() as report:
        loop.problem.solve(x0, loop.plant.setpoint(0), u0, loop.problem.initial_guess(x0, u0))
        nlp.set_ipopt_config(config)  # MUMPS reports again when the reporting solver is freed
        flush_fortran_output()
    used = {int(m) for m in re.findall(r"Ordering option effectively used\s*=\s*(\d+)", report.text)}
    return "mumps " + "/".join(ORDERING_NAMES.get(u, str(u)) for u in sorted(used))


def main(argv=None):
    from surrogate_nmpc import build
    from surrogate_nmpc.errors import ConfigError
    from surrogate_nmpc.plugins import load_registry

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cases", nargs="*", default=DEFAULT_CASES, choices=sorted(CASES))
    parser.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--steps", type=int, default=3, help="closed-loop steps per run (the first is the cold solve)"
    )
    args = parser.parse_args(argv)
    registry = load_registry()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.steps} steps, {args.repeats} repetitions, medians"
    )
    header = (
        f"{'case':34} {'setting':12} {'ran':12} {'first s':>8} {'avg s':>8} {'iters':>6} {'s/iter':>8}"
        f" {'first/ref':>10} {'avg/ref':>8}"
    )
    print(header)
    print("-" * len(header), flush=True)
    for case in args.cases:
        config = {**CASES[case], "steps": args.steps}
        if (why := buildable(registry, config)) is not None:
            print(f"{case:34} skipped: {why}", flush=True)
            continue
        loop = build(config, registry)
        nlp, default = loop.problem.nlp, loop.experiment.backend.config
        settings, ran = {}, {}
        for label in args.settings:
            candidate = default.model_copy(update=SETTINGS[label])
            try:
                # the backend's option check, as a user's build does it
                type(loop.experiment.backend)(candidate).preflight()
            except ConfigError as exc:
                print(f"{case:34} {label:12} refused: {exc}", flush=True)
                continue
            settings[label] = candidate
            ran[label] = effective_solver(nlp, loop, candidate)
        times = {label: {"first": [], "avg": [], "iters": []} for label in settings}
        order = list(settings.items())
        # each repetition starts one setting later: no setting always first
        for repetition in range(args.repeats):
            for label, candidate in order[repetition % len(order) :] + order[: repetition % len(order)]:
                nlp.set_ipopt_config(candidate)
                with tempfile.TemporaryDirectory() as out:
                    summary = loop.run(out)
                t = times[label]
                t["first"].append(summary["solve_time_first_s"])
                t["avg"].append(summary["solve_time_avg_s"])  # NaN with --steps 1: no later step
                t["iters"].append(summary["iterations_avg"])
        medians = {label: {k: statistics.median(v) for k, v in t.items()} for label, t in times.items()}
        reference = medians.get("mumps auto")
        chosen = {k: getattr(default, k) for k in ("linear_solver", "mumps_ordering")}
        for label, m in medians.items():
            mark = "*" if all(getattr(settings[label], k) == v for k, v in chosen.items()) else " "
            ratios = (
                f"{m['first'] / reference['first']:9.2f}x {m['avg'] / reference['avg']:7.2f}x"
                if reference
                else ""
            )
            print(
                f"{case:34} {mark}{label:11} {ran[label]:12} {m['first']:8.3f} {m['avg']:8.4f} {m['iters']:6.1f}"
                f" {m['avg'] / max(m['iters'], 1):8.4f} {ratios}",
                flush=True,
            )


if __name__ == "__main__":
    main()
