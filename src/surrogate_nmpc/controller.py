"""The one closed-loop controller: every combination runs through this loop, so timings compare.

Per step: measure, solve (warm-started from the previous plan shifted by one step), apply u_0 to the
plant, advance one sampling time. A failed solve is recorded with its status and the controller
carries on with the previous plan shifted (or holds the last input). Nothing is rebuilt in the loop.
A run can stop at a deadline between steps and be resumed later from its records.
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .assembly import Experiment
from .errors import PlantSimulationError, SolveError
from .interrupts import interrupt_on_signals, take_request
from .results import RunRecorder, StepRecord, read_steps, summarize


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (ru_maxrss is KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


class ClosedLoop:
    def __init__(self, experiment: Experiment):
        self.experiment = experiment
        self.plant = experiment.plant
        start = time.perf_counter()
        self.problem = experiment.transcriber.build(
            experiment.plant, experiment.embedding, experiment.backend, experiment.surrogate
        )
        self.build_time_s = time.perf_counter() - start

    def run(
        self,
        out_dir: str | Path,
        n_steps: int | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
        resume: bool = False,
        deadline: float | None = None,
    ) -> dict:
        """Run the closed loop, writing records to `out_dir`; returns the summary (also on disk).

        The summary is written when the run starts and again however it ends (plant failure, failed
        solve with `fail_on_solve_error`, Ctrl-C, `deadline` reached); its `completed` field says how.
        `resume=True` keeps the steps already recorded in `out_dir` and continues after the last one:
        the plant is advanced from that step's state and input, and the first new solve starts from
        the initial guess (the shifted plan of the interrupted run is not on disk). `deadline` is a
        `time.monotonic()` value checked between steps.
        """
        plant, problem = self.plant, self.problem
        n_steps = n_steps or self.experiment.resolved["steps"]
        fail_fast = self.experiment.resolved["fail_on_solve_error"]
        previous = [StepRecord(**step) for step in read_steps(out_dir, tolerate_truncation=True)] if resume else []
        recorder = RunRecorder(out_dir, previous)
        u_lo, u_hi = plant.input_bounds()
        if previous:
            last = previous[-1]
            u_prev = np.asarray(last.u, dtype=float)
            x = plant.simulate(np.asarray(last.x, dtype=float), u_prev)
        else:
            x, u_prev = plant.initial_state(), plant.initial_input()
        guess = problem.initial_guess(x, u_prev)
        fallback_plan = None
        ended = "completed"
        recorder.write_summary(self.summary(recorder.steps, "running"))
        with interrupt_on_signals():
            try:
                for k in range(len(previous), n_steps):
                    if deadline is not None and time.monotonic() >= deadline:
                        ended = "time limit"
                        break
                    setpoint = plant.setpoint(k)
                    result, plan = problem.solve(x, setpoint, u_prev, guess)
                    if take_request():  # the solver swallowed a Ctrl-C or SIGTERM raised in its callbacks
                        raise KeyboardInterrupt
                    fallback = None
                    if result.status.success:
                        u = plan.u[0]
                        guess = fallback_plan = problem.shift(plan)
                    elif fail_fast:
                        raise SolveError(f"step {k}: solve failed with status {result.status.value} ({result.message})")
                    elif fallback_plan is not None:
                        u, fallback = fallback_plan.u[0], "previous plan shifted"
                        guess = fallback_plan = problem.shift(fallback_plan)
                    else:
                        u, fallback = u_prev, "held last input"
                        guess = problem.initial_guess(x, u_prev)
                    u = np.clip(np.asarray(u, dtype=float), u_lo, u_hi)
                    step = StepRecord(
                        k=k, t=k * plant.config.dt, setpoint=setpoint.tolist(), x=x.tolist(),
                        y=plant.outputs(x).tolist(), u=u.tolist(), solve_time_s=result.solve_time_s,
                        iterations=result.iterations, status=result.status.value,
                        objective=result.objective if np.isfinite(result.objective) else None, fallback=fallback,
                    )
                    recorder.record(step)
                    if on_step is not None:
                        on_step(step)
                    x = plant.simulate(x, u)
                    if not np.all(np.isfinite(x)):
                        raise PlantSimulationError(f"step {k}: the plant state became non-finite under input {u.tolist()}")
                    u_prev = u
            except KeyboardInterrupt:
                ended = "interrupted"
                raise
            except Exception as exc:
                ended = f"failed: {exc}"
                raise
            finally:
                recorder.close()
                summary = self.summary(recorder.steps, ended)
                recorder.write_summary(summary)
        return summary

    def summary(self, steps, ended: str) -> dict:
        exp = self.experiment
        return {
            "config": exp.resolved,
            "completed": ended,
            "n_variables": self.problem.n_variables,
            "n_constraints": self.problem.n_constraints,
            "build_time_s": self.build_time_s,
            "peak_rss_mb": peak_rss_mb(),
            **summarize(steps, self.plant.OUTPUTS, self.plant.config.dt),
            "solver": self.problem.solver_info(),
            "plant": {
                "fields": list(self.plant.FIELDS), "inputs": list(self.plant.INPUTS),
                "outputs": list(self.plant.OUTPUTS), "units": self.plant.UNITS,
                "state_bounds": [b.tolist() for b in self.plant.state_bounds()],
                "input_bounds": [b.tolist() for b in self.plant.input_bounds()],
            },
        }
