"""Mechanistic NMPC solve times of Benchmarks 1 and 2 on every available algebraic backend, next to the paper's.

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
    parser.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: the benchmark's)")
    parser.add_argument("--plants", nargs="*", default=["b1", "b2"])
    args = parser.parse_args(argv)
    registry = load_registry()
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    header = f"{'plant':6} {'backend':16} {'build s':>9} {'avg s':>9} {'first s':>9} {'paper avg':>10} {'paper first':>12} {'paper/ours avg':>15}"
    print(header)
    print("-" * len(header))
    for plant in args.plants:
        backends = sorted({b for p, s, e, b, t in compatible_combinations(registry, plant)
                           if s is None and e == "mechanistic" and t == "direct"
                           and registry.get("backend", b).availability()})
        for backend in backends:
            builds, avgs, firsts = [], [], []
            for _ in range(args.repeats):
                loop = build({"plant": plant, "backend": backend, "steps": args.steps}, registry)
                with tempfile.TemporaryDirectory() as out:
                    summary = loop.run(out)
                builds.append(summary["build_time_s"])
                avgs.append(summary["solve_time_avg_s"])
                firsts.append(summary["solve_time_first_s"])
            avg, first = statistics.median(avgs), statistics.median(firsts)
            paper_avg, paper_first = PAPER.get(plant, (float("nan"), float("nan")))
            print(f"{plant:6} {backend:16} {statistics.median(builds):9.3f} {avg:9.4f} {first:9.4f} "
                  f"{paper_avg:10.3f} {paper_first:12.3f} {paper_avg / avg:14.1f}x")


if __name__ == "__main__":
    main()
