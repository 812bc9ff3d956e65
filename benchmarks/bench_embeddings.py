"""Solve times of every surrogate embedding x backend on Benchmarks 1 and 2, next to the paper's Table 3.

Run on demand: `python benchmarks/bench_embeddings.py [--plants b1 b2] [--steps N]`. Every row runs
the closed loop in this one process, one after the other; per-solve figures are the average and the
median over the steps after the first, the first solve apart. Also printed: structured vs dense EFE
derivatives and ECE with and without forward-pass initialization of the auxiliary variables.
"""

from __future__ import annotations

import argparse
import platform
import tempfile

from surrogate_nmpc import build
from surrogate_nmpc.plugins import load_registry

#: paper Table 3: (plant, approach, model) -> (average s, first s, variables)
PAPER = {
    ("b1", "ece-fs", "pinn"): (1.180, 12.299, 15120), ("b1", "ece-rs", "pinn"): (1.332, 2.216, 2320),
    ("b1", "efe", "pinn"): (0.402, 1.890, 430), ("b1", "ece-fs", "picnn"): (5.382, 48.361, 33920),
    ("b1", "efe", "picnn"): (1.427, 4.377, 430), ("b1", "mechanistic", None): (0.120, 0.273, 1461),
    ("b2", "ece-fs", "picnn"): (20.047, 425.341, 39680), ("b2", "efe", "picnn"): (9.586, 35.356, 860),
    ("b2", "mechanistic", None): (0.467, 2.107, 2922),
}

#: (label, embedding, embedding options, backend) for each surrogate
ROWS = [
    ("efe", "efe", {}, "pyomo-cyipopt"),
    ("efe", "efe", {}, "casadi-ipopt"),
    ("efe dense", "efe", {"derivatives": "dense"}, "pyomo-cyipopt"),
    ("ece-rs", "ece-rs", {}, "pyomo-cyipopt"),
    ("ece-fs", "ece-fs", {}, "pyomo-cyipopt"),
    ("ece-fs cold", "ece-fs", {"initialize": False}, "pyomo-cyipopt"),
]
SURROGATES = {"b1": ("pinn", "picnn"), "b2": ("picnn",)}


def run_row(plant, surrogate, embedding, options, backend, steps):
    config = {"plant": plant, "embedding": {"name": embedding, "options": options}, "backend": backend, "steps": steps}
    if surrogate:
        config["surrogate"] = surrogate
    loop = build(config)
    with tempfile.TemporaryDirectory() as out:
        return loop.run(out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--plants", nargs="*", default=["b1", "b2"])
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args(argv)
    registry = load_registry()
    print(f"machine: {platform.machine()}, python {platform.python_version()}; {args.steps} closed-loop steps per row")
    header = (f"{'plant':5} {'model':6} {'approach':12} {'backend':14} {'vars':>6} {'build s':>8} {'first s':>8} "
              f"{'avg s':>8} {'median s':>9} {'iters':>6} {'first/avg':>9} {'paper avg':>9} {'paper first':>11} {'paper vars':>10}")
    print(header)
    print("-" * len(header))
    for plant in args.plants:
        rows = [("mechanistic", None, "mechanistic", {}, "casadi-ipopt")]
        rows += [(label, s, e, o, b) for s in SURROGATES.get(plant, ()) if s in registry.names("surrogate")
                 for label, e, o, b in ROWS]
        summaries = {}
        for label, surrogate, embedding, options, backend in rows:
            summary = run_row(plant, surrogate, embedding, options, backend, args.steps)
            summaries[label, surrogate, backend] = summary
            paper = PAPER.get((plant, label, surrogate), (float("nan"),) * 3) if " " not in label else (float("nan"),) * 3
            print(f"{plant:5} {surrogate or '-':6} {label:12} {backend:14} {summary['n_variables']:6d} {summary['build_time_s']:8.2f} "
                  f"{summary['solve_time_first_s']:8.3f} {summary['solve_time_avg_s']:8.3f} {summary['solve_time_median_s']:9.3f} "
                  f"{summary['iterations_avg']:6.1f} {summary['solve_time_first_s'] / summary['solve_time_avg_s']:9.1f} "
                  f"{paper[0]:9.3f} {paper[1]:11.3f} {paper[2]:10.0f}", flush=True)
        for surrogate in SURROGATES.get(plant, ()):
            structured = summaries.get(("efe", surrogate, "pyomo-cyipopt"))
            dense = summaries.get(("efe dense", surrogate, "pyomo-cyipopt"))
            if structured and dense:
                print(f"{plant} {surrogate}: dense / structured EFE per solve = "
                      f"{dense['solve_time_avg_s'] / structured['solve_time_avg_s']:.1f}x")


if __name__ == "__main__":
    main()
