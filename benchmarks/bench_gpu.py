"""EFE derivatives on the CPU vs a CUDA GPU: Benchmark 3's PICNN, evaluations and a short closed loop.

Run on demand: `python benchmarks/bench_gpu.py [--repeats N] [--steps N]` (defaults 5 and 5: a few
minutes). In this one process, for each device (`cpu`, then `cuda` where torch sees one):
- derivative evaluations of the horizon's equations at fresh random points of the state and input
  boxes (no cache hits): the values with the Jacobian (one forward pass, the Jacobian's transfer
  back included) and the Hessian; medians;
- a closed loop of `--steps` steps of `b3-picnn-efe-casadi-ipopt` with `device` set; median solve.
It prints GPU / CPU ratios and how far the two closed loops' inputs differ. Without CUDA it says so
after the CPU part and exits 0.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def evaluation_times(device: str, repeats: int) -> dict[str, float]:
    """Median seconds of the values + Jacobian and of the Hessian at fresh points, on `device`."""
    from surrogate_nmpc.embeddings.efe import EFEConfig, EFEEmbedding, HorizonEquations
    from surrogate_nmpc.plugins import load_registry

    registry = load_registry()
    plant = registry.get("plant", "b3").cls()
    surrogate = registry.get("surrogate", "picnn").cls()
    surrogate.bind(plant)
    d = EFEEmbedding(EFEConfig(device=device)).derivatives(plant, surrogate)
    P, M = plant.config.prediction_horizon, plant.config.control_horizon
    equations = HorizonEquations(d, P, M)
    rng = np.random.default_rng(0)
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    times = {"values + Jacobian": [], "Hessian": []}
    for k in range(repeats + 1):  # the first is a warm-up (CUDA context, kernels)
        y = np.concatenate(
            [
                rng.uniform(lo, hi, (P + 1, *plant.state_shape)).ravel(),
                rng.uniform(u_lo, u_hi, (M, plant.n_inputs)).ravel(),
            ]
        )
        lam = rng.normal(size=equations.n_equations)
        start = time.perf_counter()
        equations.residuals(y)
        equations.jacobian(y)
        middle = time.perf_counter()
        equations.hessian(y, lam)
        end = time.perf_counter()
        if k:
            times["values + Jacobian"].append(middle - start)
            times["Hessian"].append(end - middle)
    return {name: statistics.median(t) for name, t in times.items()}


def closed_loop(device: str, steps: int) -> tuple[float, np.ndarray]:
    """(median solve seconds, applied inputs) of a short b3-picnn-efe-casadi-ipopt closed loop."""
    from surrogate_nmpc import build

    loop = build(
        {
            "plant": "b3",
            "surrogate": "picnn",
            "embedding": {"name": "efe", "options": {"device": device}},
            "backend": "casadi-ipopt",
            "steps": steps,
        }
    )
    with tempfile.TemporaryDirectory() as out:
        loop.run(out, steps)
        records = [json.loads(line) for line in (Path(out) / "steps.jsonl").read_text().splitlines()]
    return statistics.median(r["solve_time_s"] for r in records), np.array([r["u"] for r in records])


def main(argv=None):
    import torch

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5, help="derivative evaluations per device")
    parser.add_argument("--steps", type=int, default=5, help="closed-loop steps per device")
    args = parser.parse_args(argv)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    gpu = torch.cuda.get_device_name(0) if len(devices) > 1 else "none"
    print(
        f"machine: {platform.machine()}, torch {torch.__version__} ({torch.get_num_threads()} CPU threads), "
        f"GPU: {gpu}; medians of {args.repeats} evaluations and of {args.steps} solves"
    )
    results = {}
    for device in devices:
        evaluations = evaluation_times(device, args.repeats)
        solve, inputs = closed_loop(device, args.steps)
        results[device] = (evaluations, solve, inputs)
        cells = ", ".join(f"{name} {1e3 * s:.1f} ms" for name, s in evaluations.items())
        print(f"{device:5} {cells}, closed-loop solve {solve:.2f} s", flush=True)
    if "cuda" not in results:
        print("no CUDA device here: CPU only, no ratios")
        return
    (cpu_eval, cpu_solve, cpu_u), (gpu_eval, gpu_solve, gpu_u) = results["cpu"], results["cuda"]
    ratios = ", ".join(f"{name} {gpu_eval[name] / cpu_eval[name]:.2f}x" for name in cpu_eval)
    print(f"cuda / cpu: {ratios}, closed-loop solve {gpu_solve / cpu_solve:.2f}x")
    print(f"largest difference of the applied inputs, cuda vs cpu: {np.abs(gpu_u - cpu_u).max():.2e}")


if __name__ == "__main__":
    main()
