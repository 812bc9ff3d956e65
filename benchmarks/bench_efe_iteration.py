"""Where an EFE Ipopt iteration's time goes: torch derivatives, callback glue, Ipopt itself.

Run on demand: `python benchmarks/bench_efe_iteration.py [--cases b1:pinn:casadi-ipopt ...] [--steps N]`.
Each case runs a short closed loop of the EFE embedding (the benchmark's own horizon) with Ipopt's
timing statistics switched on, and times, summed over every solve and divided by the iterations:
- torch: `StepDerivatives` forward pass (values and tangents), Jacobians and Hessians (the network
  and its derivatives in torch);
- equations: the rest of `HorizonEquations` (y into steps, numpy <-> torch, the sparsity patterns);
- callbacks: what the modelling layer spends around the equations (casadi-ipopt: the nlp_g, nlp_jac_g
  and nlp_hess_l Functions' wall time less the equations'; pyomo-cyipopt: Ipopt's "Function
  Evaluations" less the equations', i.e. PyNumero and the grey box);
- KKT solves: Ipopt's PDSystemSolverTotal (MUMPS factorizations and back-solves of the Newton
  system; Ipopt's own LinearSystemFactorization entry stays 0 with MUMPS);
- Ipopt rest: the solve's wall time less all of the above.
The wrappers add a little time of their own; compare rows, not digits.
"""

from __future__ import annotations

import argparse
import collections
import platform
import re
import tempfile
import time

TIMING = re.compile(r"^\s*(\w[\w ]*?)\.*:\s+[\d.]+ \(sys:\s+[\d.]+ wall:\s+([\d.]+)\)", re.MULTILINE)


def timed(totals, key, fn):
    """fn, adding the seconds of each call to totals[key]."""

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - start

    return wrapper


def run_case(plant, surrogate, backend, steps):
    from surrogate_nmpc import build
    from surrogate_nmpc.backends import casadi_ipopt
    from surrogate_nmpc.backends.ipopt_options import captured_stdout
    from surrogate_nmpc.embeddings import efe
    from surrogate_nmpc.networks import torch_eval

    totals = collections.Counter()
    patched = []

    def patch(cls, name, key):
        original = getattr(cls, name)
        patched.append((cls, name, original))
        setattr(cls, name, timed(totals, key, original))

    for name in ("forward", "jacobians", "hessians"):
        patch(torch_eval.StepDerivatives, name, "torch")
    for name in ("residuals", "jacobian", "hessian"):
        patch(efe.HorizonEquations, name, "equations")
    solve = casadi_ipopt.CasadiNLP.solve

    def casadi_solve(self, *args):
        result = solve(self, *args)
        stats = self.solver.stats()
        for fn in ("nlp_g", "nlp_jac_g", "nlp_hess_l"):
            totals["casadi functions"] += stats.get(f"t_wall_{fn}", 0.0)
        return result

    casadi_ipopt.CasadiNLP.solve = casadi_solve
    try:
        loop = build(
            {
                "plant": plant,
                "surrogate": surrogate,
                "embedding": "efe",
                "backend": {
                    "name": backend,
                    "options": {"print_level": 3, "options": {"print_timing_statistics": "yes"}},
                },
                "steps": steps,
            }
        )
        totals.clear()  # the build's own evaluations (initial guess) are not iterations
        with tempfile.TemporaryDirectory() as out, captured_stdout() as capture:
            loop.run(out, steps)
        log = capture.text
    finally:
        casadi_ipopt.CasadiNLP.solve = solve
        for cls, name, original in patched:
            setattr(cls, name, original)
    wall = collections.Counter()
    for name, seconds in TIMING.findall(log):
        wall[name.strip()] += float(seconds)
    iterations = sum(int(n) for n in re.findall(r"Number of Iterations\.*:\s+(\d+)", log))
    solve_s = wall["OverallAlgorithm"]
    equations = totals["equations"] - totals["torch"]
    if backend == "casadi-ipopt":
        callbacks = totals["casadi functions"] - totals["equations"]
    else:
        callbacks = wall["Function Evaluations"] - totals["equations"]
    parts = {
        "torch": totals["torch"],
        "equations": equations,
        "callbacks": callbacks,
        "KKT solves": wall["PDSystemSolverTotal"],
    }
    parts["Ipopt rest"] = solve_s - sum(parts.values())
    return iterations, solve_s, parts


def main(argv=None):
    import torch

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--cases",
        nargs="*",
        default=["b1:pinn:casadi-ipopt", "b1:pinn:pyomo-cyipopt", "b3:picnn:casadi-ipopt"],
        help="plant:surrogate:backend",
    )
    parser.add_argument("--steps", type=int, default=3, help="closed-loop steps per case")
    args = parser.parse_args(argv)
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads); sums over {args.steps} solves / Ipopt iterations"
    )
    names = ["torch", "equations", "callbacks", "KKT solves", "Ipopt rest"]
    print(f"{'case':28} {'iters':>5} {'ms/iter':>8} " + " ".join(f"{n + ' ms':>15}" for n in names))
    for case in args.cases:
        plant, surrogate, backend = case.split(":")
        iterations, solve_s, parts = run_case(plant, surrogate, backend, args.steps)
        per = 1e3 / max(iterations, 1)
        cells = " ".join(
            f"{per * parts[n]:8.2f} ({100 * parts[n] / solve_s:3.0f}%)" if solve_s else f"{'-':>15}"
            for n in names
        )
        print(f"{case:28} {iterations:5d} {per * solve_s:8.2f} {cells}", flush=True)


if __name__ == "__main__":
    main()
