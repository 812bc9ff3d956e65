"""ReLU-family networks against a tanh network of the same size, in every network embedding.

Run on demand: `python benchmarks/bench_kinked_networks.py [--steps 20] [--tolerances 1e-3 ...] [--exact]`.
Three networks of Benchmark 1's step are trained here as a user would (supervised, on the plant's own
backward-Euler step at random points of its box, Adam on the mean squared error; not by the library):
ReLU 12-24-24-10, LeakyReLU(0.2) 12-32-16-10 and tanh 12-24-24-10. Each runs a closed loop of
`--steps` steps on the full Benchmark 1 horizon in efe (casadi-ipopt, pyomo-cyipopt), ece-rs
(casadi-ipopt, pyomo-cyipopt), ece-fs (casadi-ipopt, pyomo-cyipopt) and single shooting, with the
kinks smoothed at each `--tolerances` value (the embeddings' `kink_tolerance`; default: the
library's default) and, with `--exact`, kept exact (3 steps: such solves take tens of seconds).
torch's training is not bit-reproducible from run to run here, so the networks differ slightly
between runs; compare the rows of one run. Printed per row: failed
solves, median solve time (after the first), mean iterations, the smoothing's sharpness and
measured difference, ISE, and the ratio of the median time to the tanh network's on the same row.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time

import numpy as np

ROWS = [
    ("efe", "casadi-ipopt", "direct"),
    ("efe", "pyomo-cyipopt", "direct"),
    ("ece-rs", "casadi-ipopt", "direct"),
    ("ece-rs", "pyomo-cyipopt", "direct"),
    ("ece-fs", "casadi-ipopt", "direct"),
    ("ece-fs", "pyomo-cyipopt", "direct"),
    ("efe", "scipy-slsqp", "shooting"),
]
NETWORKS = {
    "relu 24-24": ("relu", (24, 24)),
    "leaky_relu(0.2) 32-16": ("leaky", (32, 16)),
    "tanh 24-24": ("tanh", (24, 24)),
}


def user_network(plant, kind: str, widths, n: int = 3000, epochs: int = 2000):
    """A torch MLP on [x flat, u] -> x_next with its own z-scoring inside, fitted to the plant's step."""
    import torch

    rng = np.random.default_rng(0)
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    x = rng.uniform(lo, hi, (n, *plant.state_shape))
    u = rng.uniform(u_lo, u_hi, (n, plant.n_inputs))
    x_next = np.stack([plant.predict_step(a, b) for a, b in zip(x, u)])
    v = torch.tensor(np.concatenate([x.reshape(n, -1), u], axis=1))
    y = torch.tensor(x_next.reshape(n, -1))
    act = {"relu": torch.nn.ReLU, "leaky": lambda: torch.nn.LeakyReLU(0.2), "tanh": torch.nn.Tanh}[kind]
    layers, width = [], v.shape[1]
    for w in widths:
        layers += [torch.nn.Linear(width, w), act()]
        width = w
    torch.manual_seed(0)
    body = torch.nn.Sequential(*layers, torch.nn.Linear(width, y.shape[1])).double()
    v_mean, v_std, y_mean, y_std = v.mean(0), v.std(0), y.mean(0), y.std(0)

    class UserMLP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.body = body

        def forward(self, v):
            return y_mean + y_std * self.body((v - v_mean) / v_std)

    module = UserMLP()
    optimizer = torch.optim.Adam(module.parameters(), lr=3e-3)
    for _ in range(epochs):
        optimizer.zero_grad()
        loss = ((module(v) - y) ** 2).mean()
        loss.backward()
        optimizer.step()
    return module.eval().requires_grad_(False), float(loss.detach().sqrt())


def run(surrogate, row, steps, embedding_options, out):
    from surrogate_nmpc import build

    embedding, backend, transcriber = row
    config = {
        "plant": "b1",
        "embedding": {"name": embedding, "options": embedding_options},
        "backend": backend,
        "transcriber": transcriber,
        "steps": steps,
    }
    loop = build(config, surrogate=surrogate)
    summary = loop.run(out, overwrite=True)
    records = [json.loads(line) for line in open(f"{out}/steps.jsonl", encoding="utf-8")]
    times = [r["solve_time_s"] for r in records][1:] or [records[0]["solve_time_s"]]
    iterations = [r["iterations"] for r in records if r["iterations"] is not None]
    return {
        "failed": summary["n_failed"],
        "median_s": statistics.median(times),
        "iterations": statistics.fmean(iterations) if iterations else float("nan"),
        "ise": sum(summary["ise"].values()),
        "smoothing": summary["network"]["embedding"],
    }


def main():
    import torch

    from surrogate_nmpc import from_torch
    from surrogate_nmpc.embeddings.kinks import DEFAULT_KINK_TOLERANCE
    from surrogate_nmpc.plants.pfr import IsothermalPFRPlant

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--tolerances", type=float, nargs="+", default=[DEFAULT_KINK_TOLERANCE])
    parser.add_argument("--exact", action="store_true", help="also the exact kinks (3 steps)")
    parser.add_argument("--rows", nargs="+", help="embedding:backend:transcriber rows (default: all)")
    parser.add_argument(
        "--networks", nargs="+", choices=["relu", "leaky_relu"], default=["relu", "leaky_relu"]
    )
    args = parser.parse_args()
    rows = [tuple(r.split(":")) for r in args.rows] if args.rows else ROWS
    torch.set_num_threads(1)
    print(f"{platform.processor() or platform.machine()}, {args.steps} steps of Benchmark 1 (full horizon)")
    plant = IsothermalPFRPlant()
    surrogates = {}
    chosen = {
        label: spec
        for label, spec in NETWORKS.items()
        if spec[0] == "tanh" or label.split(" ")[0].split("(")[0] in args.networks
    }
    for label, (kind, widths) in chosen.items():
        start = time.perf_counter()
        module, rmse = user_network(plant, kind, widths)
        surrogates[label] = from_torch(module, plant)
        print(
            f"trained {label}: RMSE {rmse:.2e} mol/L against the plant's step ({time.perf_counter() - start:.0f} s)"
        )
    settings = [(f"smooth tol {t:g}", {"kink_tolerance": t}, args.steps) for t in args.tolerances]
    if args.exact:
        settings.append(("exact", {"kinks": "exact"}, 3))
    header = f"{'row':34} {'network':22} {'kinks':16} {'failed':>6} {'median s':>9} {'iter':>6} {'sharp':>6} {'gap':>8} {'ISE':>9} {'x tanh':>7}"
    print(header)
    with tempfile.TemporaryDirectory() as folder:
        for row in rows:
            tanh = run(surrogates["tanh 24-24"], row, args.steps, {}, f"{folder}/tanh")
            for label in chosen:
                for name, options, steps in settings if label != "tanh 24-24" else [("-", {}, args.steps)]:
                    r = (
                        tanh
                        if label == "tanh 24-24"
                        else run(surrogates[label], row, steps, options, f"{folder}/r")
                    )
                    s = r["smoothing"] or {}
                    print(
                        f"{':'.join(row):34} {label:22} {name:16} {r['failed']:6d} {r['median_s']:9.4f} "
                        f"{r['iterations']:6.1f} {s.get('sharpness', float('nan')):6g} "
                        f"{s.get('measured_gap', float('nan')):8.1e} {r['ise']:9.3e} {r['median_s'] / tanh['median_s']:7.2f}"
                    )


if __name__ == "__main__":
    main()
