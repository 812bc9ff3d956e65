"""Real-time iterations against full solves: each benchmark's mechanistic closed loop on casadi-ipopt
(full Ipopt solves) and on casadi-rti (one Gauss–Newton QP a step), alternated in this one process.

Run on demand: `python benchmarks/bench_rti.py [--repeats N] [--plants b1 b2] [--qpsol osqp]`.
Prints, per plant, the medians over the repetitions of each loop's median time per step (after the
first) and their ratio, and the loops' summed stage costs (`testing.closed_loop_cost`) and their
relative difference: issue 28's targets are a ratio of at most 0.2 and a cost within 2 %.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from surrogate_nmpc import build
from surrogate_nmpc.testing import closed_loop_cost

STEPS = {"b1": 100, "b2": 150}


def run(plant: str, backend: dict, steps: int) -> tuple[float, float, list[dict]]:
    with tempfile.TemporaryDirectory() as folder:
        loop = build({"plant": plant, "backend": backend, "steps": steps})
        loop.run(Path(folder))
        records = [json.loads(line) for line in (Path(folder) / "steps.jsonl").read_text().splitlines()]
    median = statistics.median(r["solve_time_s"] for r in records[1:])
    return median, closed_loop_cost(loop.plant, records), records


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--plants", nargs="*", default=["b1", "b2"])
    parser.add_argument("--qpsol", default="osqp")
    args = parser.parse_args(argv)
    print(
        f"{'plant':6} {'full s/step':>12} {'rti s/step':>11} {'rti / full':>11} {'full cost':>10} {'rti cost':>10} {'cost diff':>10}"
    )
    for plant in args.plants:
        full_t, rti_t, costs = [], [], {}
        for _ in range(args.repeats):
            t, costs["full"], _ = run(plant, {"name": "casadi-ipopt"}, STEPS[plant])
            full_t.append(t)
            t, costs["rti"], records = run(
                plant, {"name": "casadi-rti", "options": {"qpsol": args.qpsol}}, STEPS[plant]
            )
            rti_t.append(t)
        full, rti = statistics.median(full_t), statistics.median(rti_t)
        diff = (costs["rti"] - costs["full"]) / costs["full"]
        print(
            f"{plant:6} {full:12.5f} {rti:11.5f} {rti / full:10.2f}x {costs['full']:10.5f} {costs['rti']:10.5f}"
            f" {diff:+10.2%}"
        )


if __name__ == "__main__":
    main()
