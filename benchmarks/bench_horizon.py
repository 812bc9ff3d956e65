"""The horizon surrogate in closed loop against the mechanistic model and the one-step network, in
this one process: each plant's full closed loop (its default steps) for the mechanistic direct
transcription on casadi-ipopt, the shipped horizon model on the condensed transcription (with
Ipopt's defaults and with its barrier started small), and the one-step network with efe.

Run on demand: `python benchmarks/bench_horizon.py [--plants b1 b2] [--repeats 2]`. Prints per row
the median over the repetitions of its median solve time (after the first), the ratio to the
mechanistic row's, the loop's summed stage cost (`testing.closed_loop_cost`) and its difference to
the mechanistic loop's, and the largest input and output differences to that loop (shares of their
ranges): issue 29's targets are a cost within 10 % and a median solve of at most 0.5x.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from surrogate_nmpc import build
from surrogate_nmpc.testing import closed_loop_cost, closed_loop_differences

SMALL_BARRIER = {"options": {"mu_init": 1e-6, "bound_push": 1e-6, "bound_frac": 1e-6}}


def rows(plant: str) -> dict[str, dict]:
    horizon = {"plant": plant, "surrogate": "horizon", "embedding": "efe", "transcriber": "condensed"}
    network = "pinn" if plant == "b1" else "picnn"
    return {
        "mechanistic, direct": {"plant": plant, "backend": "casadi-ipopt"},
        "horizon, condensed": {**horizon, "backend": "casadi-ipopt"},
        "horizon, condensed, barrier started small": {
            **horizon,
            "backend": {"name": "casadi-ipopt", "options": SMALL_BARRIER},
        },
        f"{network}, efe, direct": {"plant": plant, "surrogate": network, "embedding": "efe"},
    }


def closed_loop(experiment: dict):
    loop = build(experiment)
    with tempfile.TemporaryDirectory() as folder:
        loop.run(Path(folder))
        records = [json.loads(line) for line in (Path(folder) / "steps.jsonl").read_text().splitlines()]
    return loop, records


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--plants", nargs="*", default=["b1", "b2"])
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    for plant in args.plants:
        cases = rows(plant)
        times: dict[str, list[float]] = {name: [] for name in cases}
        loops = {}
        for _ in range(args.repeats):
            for name, experiment in cases.items():
                loops[name] = closed_loop(experiment)
                times[name].append(statistics.median(r["solve_time_s"] for r in loops[name][1][1:]))
        reference_loop, reference = loops["mechanistic, direct"]
        base_time = statistics.median(times["mechanistic, direct"])
        base_cost = closed_loop_cost(reference_loop.plant, reference)
        for name in cases:
            loop, records = loops[name]
            median = statistics.median(times[name])
            cost = closed_loop_cost(loop.plant, records)
            du, dy = closed_loop_differences(reference_loop.plant, records, reference)
            print(
                f"{plant} {name:44} median {median:.4f} s  {median / base_time:5.2f}x  cost {cost:.5f} "
                f"({(cost - base_cost) / base_cost:+.1%})  du {du:.3f}  dy {dy:.3f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
