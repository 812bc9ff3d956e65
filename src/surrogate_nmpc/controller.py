"""The one controller and the one closed loop: every combination runs through them, so timings compare.

`Controller.step` is one NMPC step from a measured state, for a user's own loop; `ClosedLoop.run`
steps that controller against the plant's simulator and records every step. Per step: measure,
solve (warm-started from the previous plan shifted by one step), apply u_0 to the plant, advance one
sampling time. A failed solve is recorded with its status and the controller carries on with the
previous plan shifted (or holds the last input). Nothing is rebuilt in the loop. A run can stop at
a deadline between steps and be resumed later from its records.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .assembly import Experiment
from .config import ExperimentConfig
from .errors import (
    ConfigError,
    ControllerInputError,
    ControllerInUseError,
    DiskFullError,
    PlantSimulationError,
    ProblemTooLargeError,
    SolveError,
)
from .interrupts import interrupt_on_signals, take_request
from .memory import peak_rss_mb
from .output_lock import OutputLock
from .records.recorder import DISK_FULL, RunRecorder
from .records.run_folder import combination_label, prepare_run_folder, record_build_failure
from .records.steps import StepRecord
from .records.summary import RunSummary, run_summary
from .registry import Registry
from .sizes import refuse_if_too_large
from .status import RunEnd, SolveStatus


@dataclass(frozen=True)
class SolveRecord:
    """How the last `Controller.step` went: what the solver said and how the applied input was chosen."""

    k: int
    """The controller's step count when it solved (0 for the first step after `reset`)."""
    status: SolveStatus
    """How the NLP solve ended; `status.success` says whether its plan was applied."""
    iterations: int | None
    """Solver iterations; None where the solver reported none (e.g. it refused to start)."""
    solve_time_s: float
    """Wall-clock time of the solve, in seconds."""
    objective: float | None
    """The objective at the solution; None where it was not finite."""
    message: str | None
    """The solver's own word on a failed solve (None on success)."""
    fallback: str | None
    """How the input was chosen when the solve failed: "previous plan shifted" or "held last input";
    None when the solve's own input was applied."""
    qp_time_s: float | None = None
    """Time in the solve's QPs, where the solver is a sequence of them (casadi-rti); else None."""
    full_solve_gap: float | None = None
    """Where asked (casadi-rti `full_solve_gap`): the largest difference between the applied input
    and a converged solve's, as a fraction of each input's range; else None."""


@dataclass(frozen=True)
class ControlPlan:
    """The last optimal plan over the horizon, from the measured state of its step on.

    `u` is (M, n_inputs): the free input moves in the plant's input order (inputs are held after
    M), within the input bounds; `x` is (P + 1, fields, nodes): the predicted states, `x[0]` the
    measured one (None for a transcription that keeps no states); `y` is (P + 1, n_outputs): the
    predicted controlled outputs of those states (None with `x`). Units are the plant's (`UNITS`)."""

    u: np.ndarray
    x: np.ndarray | None
    y: np.ndarray | None


def _config_or_dict(config) -> ExperimentConfig | dict:
    """What `build` takes: an `ExperimentConfig`, a dict shaped like one, or a plant's name alone
    (`"b1"`: that plant's default combination); anything else is refused."""
    if isinstance(config, str):
        return {"plant": config}
    if not isinstance(config, (ExperimentConfig, dict)):
        raise ConfigError(
            "expected an ExperimentConfig, a dict shaped like one or a plant's name such as 'b1', "
            f"got {type(config).__name__}"
        )
    return config


def assemble_experiment(
    config: ExperimentConfig | dict[str, Any] | str, registry: Registry | None = None, **instances: Any
) -> Experiment:
    """The experiment of `build` and `Controller`: a config (or a dict shaped like one, components
    given as instances in place of their choice or as keywords) checked and assembled by the registry."""
    from .assembly import assemble
    from .config import experiment_config
    from .interfaces.component import Component
    from .plugins import load_registry

    config = _config_or_dict(config)
    if not isinstance(config, ExperimentConfig):
        config = dict(config)
        for kind, value in list(config.items()):
            if isinstance(value, Component):
                instances.setdefault(kind, value)
                config[kind] = {"name": value.NAME}  # its options are the instance's (`with_instances`)
        config = experiment_config(config)
    return assemble(config, registry or load_registry(), instances)


def _build_problem(experiment: Experiment):
    """The transcribed problem, built once; a problem too large (estimated before the build, or out of
    memory during it) is refused with `ProblemTooLargeError`."""
    start = time.perf_counter()
    out_of_memory = False
    try:
        refuse_if_too_large(experiment)  # the estimated NLP against the memory available, before building
        problem = experiment.transcriber.build(
            experiment.plant, experiment.embedding, experiment.backend, experiment.surrogate
        )
    except (MemoryError, RuntimeError) as exc:
        if not is_allocation_failure(exc):
            raise
        out_of_memory = (
            True  # raised below, once the half-built problem is released with this frame's exception
        )
    if out_of_memory:
        raise ProblemTooLargeError(out_of_memory_message(experiment))
    return problem, time.perf_counter() - start


class Controller:
    """One NMPC controller for your own loop: give it the measured state, apply the input it returns.

        ctrl = Controller({"plant": "b1", "steps": 10})
        x = ctrl.plant.initial_state()
        for k in range(10):
            u = ctrl.step(x)              # (n_inputs,), in the plant's input order, within bounds
            x = my_simulator(x, u)        # one sampling time (plant.config.dt) under constant u

    `config` is what `build` takes: an `ExperimentConfig`, a dict shaped like one, or a plant's name
    alone (`"b1"`: its default combination), a component given as an instance in place of its
    choice or as a keyword (`surrogate=from_torch(...)`); it is assembled and checked the same way,
    and the problem is built once, here. An `Experiment` already assembled (`assemble_experiment`)
    is taken as it is. Each `step` solves warm-started from the previous plan
    shifted by one step, and on a failed solve falls back as the closed loop does (the previous plan
    shifted, or the last input held), or raises `SolveError` where `fail_on_solve_error` (the
    keyword, else the config's field) is true, as acados' `fail_on_nonzero_status`. `ClosedLoop.run` steps this controller: one code path. One call at a
    time: `step` or `reset` while another runs on the same controller (another thread) raises
    `ControllerInUseError` at once; build one controller per thread.

    Attributes: `plant` (the plant component: shapes, bounds, units, `simulate`), `problem` (the
    transcribed problem), `build_time_s`, `k` (steps since `reset`), `u_previous` (the input applied
    last, (n_inputs,)), `plan` (the last optimal `ControlPlan`, None before one) and `last` (the last
    step's `SolveRecord`, None before one).
    """

    def __init__(
        self,
        config: ExperimentConfig | dict[str, Any] | str | Experiment,
        registry: Registry | None = None,
        *,
        fail_on_solve_error: bool | None = None,
        **instances: Any,
    ):
        if isinstance(config, Experiment):
            if registry is not None or fail_on_solve_error is not None or instances:
                raise ConfigError(
                    "an assembled Experiment carries its registry, components and fail_on_solve_error: "
                    "give them to assemble_experiment, or give Controller a config"
                )
            experiment = config
        else:
            experiment = self._assemble(config, registry, fail_on_solve_error, instances)
        self.experiment = experiment
        self.plant = experiment.plant
        self.problem, self.build_time_s = _build_problem(experiment)
        self._busy = threading.Lock()
        self.reset()

    @staticmethod
    def _assemble(config, registry, fail_on_solve_error, instances) -> Experiment:
        if fail_on_solve_error is not None:
            if not isinstance(fail_on_solve_error, bool):
                raise ConfigError(f"fail_on_solve_error: expected true or false, got {fail_on_solve_error!r}")
            config = _config_or_dict(config)
            if isinstance(config, ExperimentConfig):
                config = config.model_copy(update={"fail_on_solve_error": fail_on_solve_error})
            else:
                config = {**config, "fail_on_solve_error": fail_on_solve_error}
        return assemble_experiment(config, registry, **instances)

    @contextlib.contextmanager
    def _one_call(self, what: str):
        """Hold the controller for one call, or refuse at once if another holds it: its plan, warm
        start and step count are one loop's, and the solver's memory is not shared safely."""
        if not self._busy.acquire(blocking=False):
            raise ControllerInUseError(
                f"Controller.{what} is not reentrant: another call on this controller is still running "
                "(another thread?); step one controller from one loop, or build one controller per thread"
            )
        try:
            yield
        finally:
            self._busy.release()

    @property
    def fail_on_solve_error(self) -> bool:
        """Whether a failed solve raises `SolveError` instead of falling back."""
        return bool(self.experiment.resolved["fail_on_solve_error"])

    def reset(self, u_previous: np.ndarray | None = None, k: int = 0) -> None:
        """Forget the plan and the warm start: the next `step` starts from the initial guess (the
        plant simulated under constant `u_previous`). `u_previous` is the input applied before that
        step, (n_inputs,) (default: the plant's `initial_input()`); `k` the step count it is at (the
        default setpoint is the plant's schedule at k), a whole number ≥ 0."""
        with self._one_call("reset"):
            plant = self.plant
            if u_previous is None:
                u_previous = plant.initial_input()
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
                raise ControllerInputError(f"k: expected a step count, a whole number >= 0, got {k!r}")
            self.u_previous = self._vector(u_previous, plant.n_inputs, "u_previous", "inputs", plant.INPUTS)
            self.k = int(k)
            self.plan: ControlPlan | None = None
            self.last: SolveRecord | None = None
            self._guess = None
            self._fallback_plan = None

    def step(self, x_measured: np.ndarray, setpoint: np.ndarray | None = None) -> np.ndarray:
        """The input to apply for the next sampling time (`plant.config.dt`), from the measured state.

        `x_measured`: the plant state, (fields, nodes) as `plant.state_shape` or flat (n_states,),
        finite, in the plant's units. `setpoint`: the controlled outputs' setpoints, (n_outputs,);
        None takes the plant's schedule at this step (`plant.setpoint(k)`). Returns (n_inputs,) in
        the plant's input order, clipped to the input bounds. A state or setpoint of the wrong shape,
        or not finite, or a setpoint outside the output bounds (`plant.output_bounds()`), raises
        `ControllerInputError`; a failed solve falls back (see `last.fallback`) or raises `SolveError`
        where `fail_on_solve_error`.
        """
        with self._one_call("step"):
            return self._step(x_measured, setpoint)

    def _step(self, x_measured, setpoint) -> np.ndarray:
        plant, problem = self.plant, self.problem
        x = self._state(x_measured)
        if setpoint is None:
            setpoint = plant.setpoint(self.k)
        setpoint = self._vector(setpoint, plant.n_outputs, "setpoint", "outputs", plant.OUTPUTS)
        outside = plant.setpoint_outside_bounds(setpoint)
        if outside is not None:
            raise ControllerInputError(
                f"setpoint: {outside[1]} (the state bounds at the output's node); setpoints must lie within them"
            )
        k, u_prev = self.k, self.u_previous
        if self._guess is None:
            self._guess = problem.initial_guess(x, u_prev)
        result, plan = problem.solve(x, setpoint, u_prev, self._guess)
        if take_request():  # the solver swallowed a Ctrl-C or SIGTERM raised in its callbacks
            raise KeyboardInterrupt
        fallback = None
        if result.status.success:
            u = plan.u[0]
            self._guess = self._fallback_plan = problem.shift(plan)
            self.plan = self._control_plan(plan)
        elif self.fail_on_solve_error:
            self.last = self._record(k, result, None)
            raise SolveError(f"step {k}: solve failed with status {result.status.value} ({result.message})")
        elif self._fallback_plan is not None:
            u, fallback = self._fallback_plan.u[0], "previous plan shifted"
            self._guess = self._fallback_plan = problem.shift(self._fallback_plan)
        else:
            u, fallback = u_prev, "held last input"
            self._guess = problem.initial_guess(x, u_prev)
        u = np.clip(np.asarray(u, dtype=float), *plant.input_bounds())
        self.last = self._record(k, result, fallback)
        self.u_previous, self.k = u, k + 1
        return u.copy()

    def _record(self, k: int, result, fallback: str | None) -> SolveRecord:
        return SolveRecord(
            k=k,
            status=result.status,
            iterations=result.iterations,
            solve_time_s=result.solve_time_s,
            objective=float(result.objective) if np.isfinite(result.objective) else None,
            message=None if result.status.success else (result.message or result.status.value),
            fallback=fallback,
            qp_time_s=result.qp_time_s,
            full_solve_gap=result.full_solve_gap,
        )

    def _control_plan(self, plan) -> ControlPlan:
        x = None if plan.x is None else np.array(plan.x, dtype=float)
        y = None if x is None else np.asarray(self.plant.outputs(x), dtype=float).T
        return ControlPlan(u=np.array(plan.u, dtype=float), x=x, y=y)

    def _state(self, x) -> np.ndarray:
        plant = self.plant
        shape = plant.state_shape
        expected = f"a state of shape {shape} (or {plant.n_states} values) for plant {plant.NAME!r}"
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ControllerInputError(f"x_measured: expected {expected}, got {type(x).__name__}") from None
        if x.shape != shape:
            if x.shape != (plant.n_states,):
                raise ControllerInputError(f"x_measured: expected {expected}, got shape {x.shape}")
            x = x.reshape(shape)
        bad = np.argwhere(~np.isfinite(x))
        if len(bad):
            f, v = bad[0]
            raise ControllerInputError(
                f"x_measured: expected finite values, got {x[f, v]} for {plant.FIELDS[f]} at node {v}"
                + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else "")
            )
        return x

    @staticmethod
    def _vector(value, n: int, what: str, of: str, names) -> np.ndarray:
        expected = f"{n} value{'s' if n != 1 else ''} ({', '.join(names)})"
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ControllerInputError(f"{what}: expected {expected}, got {type(value).__name__}") from None
        if array.ndim > 1 or array.size != n:
            raise ControllerInputError(f"{what}: expected {expected}, got shape {array.shape}")
        array = array.reshape(n)
        if not np.all(np.isfinite(array)):
            raise ControllerInputError(f"{what}: expected finite {of}, got {array.tolist()}")
        return array


class ClosedLoop:
    """A controller and the plant's own simulator in a loop, every step recorded (`run`).

    `plant`, `problem` and `build_time_s` are its controller's (`controller`)."""

    def __init__(self, experiment: Experiment):
        self.experiment = experiment
        self.controller = Controller(experiment)
        self.plant = self.controller.plant
        self.problem = self.controller.problem
        self.build_time_s = self.controller.build_time_s
        #: the state after the last recorded step, for the summary (None while a step runs)
        self.final_state: list | None = None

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
        run writes. `deadline` is a `time.monotonic()` value checked between steps. A full disk
        ends the run as interrupted (reason "disk full"; resumable) with a one-line `DiskFullError`
        saying how many steps were kept.
        """
        with OutputLock(out_dir, "run folder"):
            previous = prepare_run_folder(
                out_dir,
                self.experiment.resolved,
                resume=resume,
                overwrite=overwrite,
                defaults=self.experiment.option_defaults,
            )
            n_steps = n_steps or self.experiment.resolved["steps"]
            if len(previous) > n_steps:
                raise ConfigError(
                    f"cannot resume {out_dir} for {n_steps} steps: it holds {len(previous)} already "
                    "(ask for as many or more, or --overwrite)"
                )
            if hasattr(self.problem, "log_into"):  # a plugin's need not derive from TranscribedProblem
                self.problem.log_into(out_dir)  # the solver's own log file, where asked for
            recorder = RunRecorder(out_dir, self.summary, previous, replace=overwrite)
            return self._run(recorder, previous, n_steps, on_step, deadline)

    def _run(
        self, recorder: RunRecorder, previous: list[StepRecord], n_steps: int, on_step, deadline
    ) -> dict:
        plant, controller = self.plant, self.controller
        if previous:
            last = previous[-1]
            u_prev = np.asarray(last.u, dtype=float)
            x = plant.simulate(np.asarray(last.x, dtype=float), u_prev)
            controller.reset(u_previous=u_prev, k=len(previous))
        else:
            x = plant.initial_state()
            controller.reset()
        self.final_state = None  # the running summary has none
        final = x  # the state after the last recorded step (None while a step's is not known yet)
        ended, failure, disk_full = RunEnd.COMPLETED, None, False
        with interrupt_on_signals():
            try:
                for k in range(len(previous), n_steps):
                    if deadline is not None and time.monotonic() >= deadline:
                        ended = RunEnd.TIME_LIMIT
                        break
                    setpoint = plant.setpoint(k)
                    u = controller.step(x, setpoint)
                    solved = controller.last
                    assert solved is not None  # every step records how it went
                    step = StepRecord(
                        k=k,
                        t=k * plant.config.dt,
                        setpoint=setpoint.tolist(),
                        x=x.tolist(),
                        y=plant.outputs(x).tolist(),
                        u=u.tolist(),
                        solve_time_s=solved.solve_time_s,
                        iterations=solved.iterations,
                        status=solved.status,
                        objective=solved.objective,
                        fallback=solved.fallback,
                        message=solved.message,
                        qp_time_s=solved.qp_time_s,
                        full_solve_gap=solved.full_solve_gap,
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
                    final = x
            except DiskFullError:  # resumable once there is room: the steps that fitted are kept
                ended, failure, disk_full = RunEnd.INTERRUPTED, DISK_FULL, True
            except KeyboardInterrupt:
                ended = RunEnd.INTERRUPTED
                raise
            except Exception as exc:
                ended, failure = RunEnd.FAILED, str(exc)
                raise
            finally:
                self.final_state = None if final is None else np.asarray(final, dtype=float).tolist()
                try:
                    summary = recorder.finish(ended, failure)
                except DiskFullError:
                    disk_full = True
        if disk_full:
            raise recorder.disk_full()
        return summary.as_dict()

    def summary(self, steps: list[StepRecord], ended: RunEnd, failure: str | None = None) -> RunSummary:
        """What `summary.json` holds for these steps and this ending."""
        exp = self.experiment
        # a shooting problem leaves the solver's description to its backend, which holds the solver
        solver = self.problem.solver_info() or getattr(exp.backend, "solver_info", dict)()
        return run_summary(
            exp.resolved,
            self.plant,
            steps,
            ended,
            failure,
            build_time_s=self.build_time_s,
            n_variables=self.problem.n_variables,
            n_constraints=self.problem.n_constraints,
            final_state=self.final_state,
            solver=solver,
            network=network_record(exp),
        )


def network_record(experiment: Experiment) -> dict[str, Any] | None:
    """`summary.json["network"]`: the surrogate's bind check and what the embedding did to it."""
    if experiment.surrogate is None:
        return None
    return {"bind": experiment.surrogate.bind_record(), "embedding": experiment.embedding.build_record()}


def build_into(experiment: Experiment, out_dir: str | Path) -> ClosedLoop:
    """The closed loop of an assembled experiment that is to run into `out_dir`. A problem that cannot
    be built (`ProblemTooLargeError`: refused by its size estimate, or out of memory building) leaves
    the summary of a failed run there, saying why (unless the folder holds recorded steps), and is
    raised."""
    start = time.perf_counter()
    try:
        return ClosedLoop(experiment)
    except ProblemTooLargeError as exc:
        record_build_failure(
            out_dir,
            run_summary(
                experiment.resolved,
                experiment.plant,
                [],
                RunEnd.FAILED,
                str(exc),
                build_time_s=time.perf_counter() - start,
            ),
        )
        raise


def build(
    config: ExperimentConfig | dict[str, Any], registry: Registry | None = None, **instances: Any
) -> ClosedLoop:
    """Assemble a ClosedLoop from an ExperimentConfig or a dict shaped like one (the problem is built once).

    A component may be given as an instance, as a keyword (`surrogate=from_torch(module, plant)`) or in
    place of its choice in the dict; it is checked like a named one and used as it is. Unknown
    names, bad options, incompatible or unavailable components raise a `ConfigError` (or
    `UnavailablePluginError`) before anything is built."""
    return ClosedLoop(assemble_experiment(config, registry, **instances))


def run(
    config: ExperimentConfig | dict[str, Any],
    out_dir: str | Path,
    n_steps: int | None = None,
    registry: Registry | None = None,
) -> dict:
    """Build and run a closed loop; records go to `out_dir` (`steps.jsonl`, `summary.json`), the
    summary is returned."""
    return build(config, registry).run(out_dir, n_steps)


def is_allocation_failure(exc: BaseException) -> bool:
    """Python's MemoryError, or C++'s std::bad_alloc as CasADi (and other extensions) raise it."""
    return isinstance(exc, MemoryError) or (isinstance(exc, RuntimeError) and "bad_alloc" in str(exc))


def out_of_memory_message(experiment: Experiment) -> str:
    """What was being built when memory ran out, and what to try instead."""
    plant, resolved = experiment.plant, experiment.resolved
    names = combination_label(resolved)
    cfg = plant.config
    peak = "" if (rss := peak_rss_mb()) is None else f" (peak {rss:.0f} MB resident)"
    return (
        f"ran out of memory building {names}: {cfg.prediction_horizon} prediction steps of {plant.n_states} states "
        f"and {plant.n_inputs} inputs{peak}; try a shorter prediction_horizon, "
        "the efe or ece-fs embedding, or a machine with more memory"
    )
