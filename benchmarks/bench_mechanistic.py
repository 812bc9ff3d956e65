"""Mechanistic NMPC solve times of Benchmarks 1 and 2 on every available backend and transcriber, next to the paper's.

Run on demand (`make bench` or `python benchmarks/bench_mechanistic.py [--repeats N] [--steps N]`).
Each combination runs the full closed loop `--repeats` times in this one process; the table shows
medians over the repetitions of the per-run average (after the first solve) and first-solve times.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile

from surrogate_nmpc import build
from surrogate_nmpc.assembly import compatible_combinations
from surrogate_nmpc.plugins import load_registry

#: paper Table 3, direct transcription of the mechanistic model: (average s, first-step s)
PAPER = {"b1": (0.120, 0.273), "b2": (0.467, 2.107)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--steps", type=int, default=None, help="closed-loop steps (default: the benchmark's)"
    )
    parser.add_argument("--plants", nargs="*", default=["b1", "b2"])
    args = parser.parse_args(argv)
    registry = load_registry()
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    header = (
        f"{'plant':6} {'backend':14} {'transcriber':12} {'build s':>8} {'avg s':>8} {'first s':>8} {'iters':>6}"
        f" {'vs casadi':>10} {'paper avg':>10} {'paper first':>12} {'paper/ours':>11}"
    )
    print(header)
    print("-" * len(header))
    for plant in args.plants:
        combos = sorted(
            {
                (b, t)
                for p, s, e, b, t in compatible_combinations(registry, plant)
                if s is None and e == "mechanistic" and registry.get("backend", b).availability()
            },
            key=lambda c: (c != ("casadi-ipopt", "direct"), c),
        )
        results = {combo: {"build": [], "avg": [], "first": [], "iters": []} for combo in combos}
        for _ in range(args.repeats):  # interleave the combinations so machine noise hits all alike
            for backend, transcriber in combos:
                loop = build(
                    {"plant": plant, "backend": backend, "transcriber": transcriber, "steps": args.steps},
                    registry,
                )
                with tempfile.TemporaryDirectory() as out:
                    summary = loop.run(out)
                r = results[backend, transcriber]
                r["build"].append(summary["build_time_s"])
                r["avg"].append(summary["solve_time_avg_s"])
                r["first"].append(summary["solve_time_first_s"])
                r["iters"].append(summary["iterations_avg"])
        reference = statistics.median(results["casadi-ipopt", "direct"]["avg"])
        paper_avg, paper_first = PAPER.get(plant, (float("nan"), float("nan")))
        for (backend, transcriber), r in results.items():
            avg = statistics.median(r["avg"])
            print(
                f"{plant:6} {backend:14} {transcriber:12} {statistics.median(r['build']):8.3f} {avg:8.4f} "
                f"{statistics.median(r['first']):8.4f} {statistics.median(r['iters']):6.1f} {avg / reference:9.2f}x"
                f" {paper_avg:10.3f} {paper_first:12.3f} {paper_avg / avg:10.1f}x"
            )


if __name__ == "__main__":
    main()
