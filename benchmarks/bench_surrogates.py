"""Evaluation time of each shipped surrogate for one sample, next to one plant simulation step and the paper's numbers.

Run on demand: `python benchmarks/bench_surrogates.py [--repeats N] [--number N] [--threads N]`.
Everything runs in this one process; each time is the median over `--repeats` repetitions of the
mean over `--number` calls, at the benchmark's initial state and input. `predict` is the public
numpy call (with its numpy <-> torch conversion), `forward` the bare float64 torch module,
`simulate` the plant's RK45 step over Δt, `backward Euler` the solved discrete step (`predict_step`).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import timeit

#: paper §4.1: (plant, surrogate) -> surrogate seconds (None: the paper has no B2 PINN); plant -> PDE simulation seconds
PAPER_SURROGATE = {
    ("b1", "pinn"): 0.000421,
    ("b1", "picnn"): 0.000436,
    ("b2", "picnn"): 0.000253,
    ("b2", "pinn"): None,
}
PAPER_PDE = {"b1": 0.000504, "b2": 0.00316}


def median_time(fn, repeats: int, number: int) -> float:
    return statistics.median(t / number for t in timeit.repeat(fn, repeat=repeats, number=number))


def main(argv=None):
    import torch

    from surrogate_nmpc.plugins import load_registry

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument(
        "--number", type=int, default=200, help="calls per repetition (a tenth of it for the plant steps)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    registry = load_registry()
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, "
        f"torch {torch.__version__} ({args.threads} thread), median of {args.repeats} repetitions"
    )
    header = (
        f"{'plant':6} {'surrogate':9} {'predict s':>10} {'forward s':>10} {'simulate s':>11} {'bwd Euler s':>12} "
        f"{'paper NN s':>11} {'paper PDE s':>12} {'simulate/predict':>17}"
    )
    print(header)
    print("-" * len(header))
    plant_steps = {}  # plant name -> (simulate s, backward Euler s), measured once per plant
    for (plant_name, surrogate_name), paper in PAPER_SURROGATE.items():
        plant = registry.get("plant", plant_name).cls()
        surrogate = registry.get("surrogate", surrogate_name).cls()
        surrogate.bind(plant)
        x, u = plant.initial_state(), plant.initial_input()
        xt, ut = torch.from_numpy(x[None]), torch.from_numpy(u[None])

        def forward():
            with torch.no_grad():
                surrogate.network(xt, ut)

        if plant_name not in plant_steps:
            steps = max(1, args.number // 10)
            plant_steps[plant_name] = (
                median_time(lambda: plant.simulate(x, u), args.repeats, steps),
                median_time(lambda: plant.predict_step(x, u), args.repeats, steps),
            )
        simulate, backward_euler = plant_steps[plant_name]
        predict = median_time(lambda: surrogate.predict(x, u), args.repeats, args.number)
        bare = median_time(forward, args.repeats, args.number)
        print(
            f"{plant_name:6} {surrogate_name:9} {predict:10.6f} {bare:10.6f} {simulate:11.6f} {backward_euler:12.6f} "
            f"{'-' if paper is None else f'{paper:.6f}':>11} {PAPER_PDE[plant_name]:12.6f} {simulate / predict:16.1f}x"
        )


if __name__ == "__main__":
    main()
