"""Single-shooting solve times on Benchmark 1 for each model, exact vs finite-difference derivatives.

Run on demand: `python benchmarks/bench_shooting.py [--steps N]`. Both derivative modes of each model
run in this one process; per-solve figures are the average and median over the steps after the
first. Paper (Table 3, finite differences): mechanistic 1.284 s, PINN 4.09 s, PICNN 5.040 s per solve.
"""

from __future__ import annotations

import argparse
import platform
import tempfile

from surrogate_nmpc import build

PAPER = {"mechanistic": (1.284, 9.342), "pinn": (4.09, 13.704), "picnn": (5.040, 13.260)}
MODELS = {"mechanistic": {}, "pinn": {"surrogate": "pinn", "embedding": "efe"}, "picnn": {"surrogate": "picnn", "embedding": "efe"}}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--models", nargs="*", default=list(MODELS), choices=list(MODELS))
    args = parser.parse_args(argv)
    print(f"machine: {platform.machine()}, python {platform.python_version()}; {args.steps} closed-loop steps per row")
    header = f"{'model':12} {'derivatives':18} {'first s':>8} {'avg s':>8} {'median s':>9} {'iters':>6} {'paper avg':>9} {'paper first':>11}"
    print(header)
    print("-" * len(header))
    for model in args.models:
        extra = MODELS[model]
        averages = {}
        for mode in ("exact", "finite-difference"):
            config = {"plant": "b1", "transcriber": {"name": "shooting", "options": {"derivatives": mode}}, "steps": args.steps, **extra}
            with tempfile.TemporaryDirectory() as out:
                s = build(config).run(out)
            averages[mode] = s["solve_time_avg_s"]
            print(f"{model:12} {mode:18} {s['solve_time_first_s']:8.3f} {s['solve_time_avg_s']:8.3f} "
                  f"{s['solve_time_median_s']:9.3f} {s['iterations_avg']:6.1f} {PAPER[model][0]:9.3f} {PAPER[model][1]:11.3f}", flush=True)
        print(f"{model:12} finite-difference / exact per solve = {averages['finite-difference'] / averages['exact']:.1f}x")


if __name__ == "__main__":
    main()
