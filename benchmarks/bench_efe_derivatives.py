"""EFE derivative evaluation: structured (layer by layer, per step) vs dense (torch.func over all of y).

Run on demand: `python benchmarks/bench_efe_derivatives.py [--repeats N] [--cases b1:pinn b3:picnn ...]`.
For each shipped surrogate, one Jacobian plus one Hessian evaluation of the horizon's equations
(the work of one Ipopt iteration), structured and dense alternately in this one process at random
points of the state and input boxes; medians. The dense reference of Benchmark 3 is slow (minutes):
give it fewer repeats.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np


def evaluation_time(equations, y, lam) -> float:
    start = time.perf_counter()
    equations.jacobian(y)
    equations.hessian(y, lam)
    return time.perf_counter() - start


def main(argv=None):
    import torch

    from surrogate_nmpc.embeddings.efe import HorizonEquations
    from surrogate_nmpc.plugins import load_registry

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--cases", nargs="*", default=["b1:pinn", "b1:picnn", "b2:picnn", "b2:pinn", "b3:picnn"]
    )
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    registry = load_registry()
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, torch {torch.__version__}, 1 thread; "
        f"{args.repeats} repetitions, medians"
    )
    print(
        f"{'plant':5} {'model':6} {'P':>3} {'vars':>6} {'structured ms':>14} {'dense ms':>12} {'dense/structured':>17}"
    )
    for case in args.cases:
        plant_name, surrogate_name = case.split(":")
        plant = registry.get("plant", plant_name).cls()
        surrogate = registry.get("surrogate", surrogate_name).cls()
        surrogate.bind(plant)
        derivatives = registry.get("embedding", "efe").cls().derivatives(plant, surrogate)
        P, M = plant.config.prediction_horizon, plant.config.control_horizon
        structured, dense = (
            HorizonEquations(derivatives, P, M),
            HorizonEquations(derivatives, P, M, dense=True),
        )
        rng = np.random.default_rng(0)
        lo, hi = plant.state_bounds()
        u_lo, u_hi = plant.input_bounds()
        times = {"structured": [], "dense": []}
        for _ in range(args.repeats):
            y = np.concatenate(
                [
                    rng.uniform(lo, hi, (P + 1, *plant.state_shape)).ravel(),
                    rng.uniform(u_lo, u_hi, (M, plant.n_inputs)).ravel(),
                ]
            )
            lam = rng.normal(size=structured.n_equations)
            times["structured"].append(evaluation_time(structured, y, lam))
            times["dense"].append(evaluation_time(dense, y, lam))
        s, d = (statistics.median(times[k]) for k in ("structured", "dense"))
        print(
            f"{plant_name:5} {surrogate_name:6} {P:3d} {structured.n_inputs:6d} {1e3 * s:14.1f} {1e3 * d:12.1f} {d / s:16.1f}x",
            flush=True,
        )


if __name__ == "__main__":
    main()
