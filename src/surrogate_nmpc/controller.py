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
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .assembly import Experiment
from .errors import ConfigError, PlantSimulationError, ProblemTooLargeError, SolveError
from .interrupts import interrupt_on_signals, take_request
from .output_lock import OutputLock
from .results import RunRecorder, StepRecord, combination_label, prepare_run_folder, provenance, summarize
from .status import RunEnd


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (ru_maxrss is KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


class ClosedLoop:
    def __init__(self, experiment: Experiment):
        self.experiment = experiment
        self.plant = experiment.plant
        start = time.perf_counter()
        out_of_memory = False
        try:
            self.problem = experiment.transcriber.build(
                experiment.plant, experiment.embedding, experiment.backend, experiment.surrogate
            )
        except ProblemTooLargeError as exc:  # refused before it was built (e.g. ece-rs's size estimate)
            exc.summary = build_failure_summary(experiment, str(exc), time.perf_counter() - start)
            raise
        except (MemoryError, RuntimeError) as exc:
            if not is_allocation_failure(exc):
                raise
            out_of_memory = (
                True  # raised below, once the half-built problem is released with this frame's exception
            )
        if out_of_memory:
            error = ProblemTooLargeError(out_of_memory_message(experiment))
            error.summary = build_failure_summary(experiment, str(error), time.perf_counter() - start)
            raise error
        self.build_time_s = time.perf_counter() - start

    def run(
        self,
        out_dir: str | Path,
        n_steps: int | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
        resume: bool = False,
        deadline: float | None = None,
        overwrite: bool = False,
    ) -> dict:
        """Run the closed loop, writing records to `out_dir`; returns the summary (also on disk).

        The summary is written when the run starts and again however it ends (plant failure, failed
        solve with `fail_on_solve_error`, Ctrl-C, `deadline` reached); its `completed` field says how.
        A folder that already holds a run is refused unless `resume` (keep its steps and continue
        after the last one, only with the configuration it was recorded with: the plant is advanced
        from that step's state and input, and the first new solve starts from the initial guess) or
        `overwrite` (replace it, once the first new step is recorded). The folder is locked while the
        run writes. `deadline` is a `time.monotonic()` value checked between steps.
        """
        with OutputLock(out_dir, "run folder"):
            previous = prepare_run_folder(
                out_dir, self.experiment.resolved, resume=resume, overwrite=overwrite
            )
            n_steps = n_steps or self.experiment.resolved["steps"]
            if len(previous) > n_steps:
                raise ConfigError(
                    f"cannot resume {out_dir} for {n_steps} steps: it holds {len(previous)} already "
                    "(ask for as many or more, or --overwrite)"
                )
            recorder = RunRecorder(out_dir, self.summary, previous, replace=overwrite)
            return self._run(recorder, previous, n_steps, on_step, deadline)

    def _run(
        self, recorder: RunRecorder, previous: list[StepRecord], n_steps: int, on_step, deadline
    ) -> dict:
        plant, problem = self.plant, self.problem
        fail_fast = self.experiment.resolved["fail_on_solve_error"]
        u_lo, u_hi = plant.input_bounds()
        if previous:
            last = previous[-1]
            u_prev = np.asarray(last.u, dtype=float)
            x = plant.simulate(np.asarray(last.x, dtype=float), u_prev)
        else:
            x, u_prev = plant.initial_state(), plant.initial_input()
        guess = problem.initial_guess(x, u_prev)
        fallback_plan = None
        self.final_state = None  # the running summary has none
        final = x  # the state after the last recorded step (None while a step's is not known yet)
        ended, failure = RunEnd.COMPLETED, None
        with interrupt_on_signals():
            try:
                for k in range(len(previous), n_steps):
                    if deadline is not None and time.monotonic() >= deadline:
                        ended = RunEnd.TIME_LIMIT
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
                        raise SolveError(
                            f"step {k}: solve failed with status {result.status.value} ({result.message})"
                        )
                    elif fallback_plan is not None:
                        u, fallback = fallback_plan.u[0], "previous plan shifted"
                        guess = fallback_plan = problem.shift(fallback_plan)
                    else:
                        u, fallback = u_prev, "held last input"
                        guess = problem.initial_guess(x, u_prev)
                    u = np.clip(np.asarray(u, dtype=float), u_lo, u_hi)
                    step = StepRecord(
                        k=k,
                        t=k * plant.config.dt,
                        setpoint=setpoint.tolist(),
                        x=x.tolist(),
                        y=plant.outputs(x).tolist(),
                        u=u.tolist(),
                        solve_time_s=result.solve_time_s,
                        iterations=result.iterations,
                        status=result.status.value,
                        objective=result.objective if np.isfinite(result.objective) else None,
                        fallback=fallback,
                        message=None if result.status.success else (result.message or result.status.value),
                    )
                    recorder.record(step)
                    final = None
                    if on_step is not None:
                        on_step(step)
                    x = plant.simulate(x, u)
                    if not np.all(np.isfinite(x)):
                        raise PlantSimulationError(
                            f"step {k}: the plant state became non-finite under input {u.tolist()}"
                        )
                    final, u_prev = x, u
            except KeyboardInterrupt:
                ended = RunEnd.INTERRUPTED
                raise
            except Exception as exc:
                ended, failure = RunEnd.FAILED, str(exc)
                raise
            finally:
                self.final_state = None if final is None else np.asarray(final, dtype=float).tolist()
                summary = recorder.finish(ended, failure)
        return summary

    def monitored_outputs(self) -> list[str]:
        """Outputs with tracking weight 0: recorded, not tracked."""
        weights = np.asarray(self.plant.output_weights(), dtype=float)
        return [name for name, w in zip(self.plant.OUTPUTS, weights) if w == 0]

    def summary(self, steps, ended: RunEnd, failure: str | None = None) -> dict:
        exp = self.experiment
        monitored = self.monitored_outputs()
        final_state = getattr(self, "final_state", None)
        solver = self.problem.solver_info() or getattr(exp.backend, "solver_info", dict)()
        return {
            "config": exp.resolved,
            "completed": ended,
            "failure": failure,
            "n_variables": self.problem.n_variables,
            "n_constraints": self.problem.n_constraints,
            "build_time_s": self.build_time_s,
            "peak_rss_mb": peak_rss_mb(),
            **summarize(steps, self.plant.OUTPUTS, self.plant.config.dt, monitored),
            # the state after the last step (steps.jsonl holds each step's state at its start), at
            # t = n_steps * dt; None while running, or where the last step's plant simulation failed
            "final_state": final_state,
            "final_t": len(steps) * self.plant.config.dt if final_state is not None else None,
            # a shooting problem leaves it to its backend, which holds the solver
            "solver": solver,
            "provenance": provenance(solver),
            "plant": {
                "fields": list(self.plant.FIELDS),
                "inputs": list(self.plant.INPUTS),
                "outputs": list(self.plant.OUTPUTS),
                "output_weights": np.asarray(self.plant.output_weights(), dtype=float).tolist(),
                "monitored_outputs": monitored,
                "units": self.plant.UNITS,
                "state_bounds": [b.tolist() for b in self.plant.state_bounds()],
                "input_bounds": [b.tolist() for b in self.plant.input_bounds()],
            },
        }


def is_allocation_failure(exc: BaseException) -> bool:
    """Python's MemoryError, or C++'s std::bad_alloc as CasADi (and other extensions) raise it."""
    return isinstance(exc, MemoryError) or (isinstance(exc, RuntimeError) and "bad_alloc" in str(exc))


def build_failure_summary(experiment: Experiment, failure: str, build_time_s: float) -> dict:
    """The summary of a run whose problem could not be built: no steps, `completed = failed` and why
    (`record_build_failure` writes it)."""
    return {
        "config": experiment.resolved,
        "completed": RunEnd.FAILED,
        "failure": failure,
        "n_variables": None,
        "n_constraints": None,
        "build_time_s": build_time_s,
        "peak_rss_mb": peak_rss_mb(),
        **summarize([], experiment.plant.OUTPUTS, experiment.plant.config.dt),
        "final_state": None,
        "final_t": None,
        "solver": {},
        "provenance": provenance(),
    }


def out_of_memory_message(experiment: Experiment) -> str:
    """What was being built when memory ran out, and what to try instead."""
    plant, resolved = experiment.plant, experiment.resolved
    names = combination_label(resolved)
    cfg = plant.config
    return (
        f"ran out of memory building {names}: {cfg.prediction_horizon} prediction steps of {plant.n_states} states "
        f"and {plant.n_inputs} inputs (peak {peak_rss_mb():.0f} MB resident); try a shorter prediction_horizon, "
        "the efe or ece-fs embedding, or a machine with more memory"
    )
