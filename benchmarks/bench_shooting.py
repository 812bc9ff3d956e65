"""Single shooting on Benchmark 1: exact derivatives vs the solver's finite differences (the paper's way).

Run on demand: `python benchmarks/bench_shooting.py [--repeats N] [--models mechanistic pinn picnn]`.
For each model, the closed loop's first solve (from the initial state, a cold guess) and its second
(one step on, from the shifted plan: what most closed-loop solves are like), exact and finite
differences alternately in this one process, so that a busy machine slows both alike; medians over the
repetitions, with the rollouts and rollout Jacobians each solve asked for.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np


def counting(rollout, counts):
    """Count the rollout model's calls in `counts` (rollouts and Jacobians) without changing them."""
    rollout_once, jacobian_once = rollout.rollout, rollout.rollout_jacobian

    def roll(*args):
        counts["rollouts"] += 1
        return rollout_once(*args)

    def jacobian(*args):
        counts["jacobians"] += 1
        return jacobian_once(*args)

    rollout.rollout, rollout.rollout_jacobian = roll, jacobian


def problems(loop):
    """The first two closed-loop solves' data: (x0, setpoint, u_previous, guess) each."""
    plant, problem = loop.plant, loop.problem
    x0, u_prev = plant.initial_state(), plant.initial_input()
    guess = problem.initial_guess(x0, u_prev)
    first = (x0, plant.setpoint(0), u_prev, guess)
    result, plan = problem.solve(*first)
    x1 = plant.simulate(x0, plan.u[0])
    return {"first": first, "second": (x1, plant.setpoint(1), plan.u[0], problem.shift(plan))}


def main(argv=None):
    from surrogate_nmpc import build

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--models", nargs="*", default=["mechanistic", "pinn", "picnn"])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}; {args.repeats} repetitions, medians"
    )
    print(
        f"{'model':11} {'solve':6} {'iterations':>10} {'exact s':>8} {'fd s':>8} {'fd/exact':>8} "
        f"{'exact rollouts+jac':>18} {'fd rollouts':>11}"
    )
    for model in args.models:
        extra = {} if model == "mechanistic" else {"surrogate": model, "embedding": "efe"}
        loops, counts = {}, {}
        for mode in ("exact", "finite-difference"):
            loops[mode] = build(
                {
                    "plant": "b1",
                    "steps": 1,
                    "transcriber": {"name": "shooting", "options": {"derivatives": mode}},
                }
                | extra
            )
            counts[mode] = {"rollouts": 0, "jacobians": 0}
            counting(loops[mode].problem.rollout, counts[mode])
        data = problems(loops["exact"])  # the same two problems for both
        for which, solve_args in data.items():
            times, iterations = {mode: [] for mode in loops}, {}
            for mode in loops:
                counts[mode].update(rollouts=0, jacobians=0)
            for _ in range(args.repeats):
                for mode, loop in loops.items():
                    start = time.perf_counter()
                    result, _ = loop.problem.solve(*solve_args)
                    times[mode].append(time.perf_counter() - start)
                    iterations[mode] = result.iterations
            exact, fd = (statistics.median(times[m]) for m in ("exact", "finite-difference"))
            ce, cf = (
                {k: v // args.repeats for k, v in counts[m].items()} for m in ("exact", "finite-difference")
            )
            ratio = statistics.median(np.array(times["finite-difference"]) / np.array(times["exact"]))
            print(
                f"{model:11} {which:6} {iterations['exact']:>4}/{iterations['finite-difference']:<5} {exact:>8.3f} {fd:>8.3f} {ratio:>7.2f}x "
                f"{ce['rollouts']:>9}+{ce['jacobians']:<8} {cf['rollouts']:>11}"
            )


if __name__ == "__main__":
    main()
