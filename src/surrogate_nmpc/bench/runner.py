"""Run a bench: each combination in its own process, with a time limit, resumable, with progress.

A crash, hang or memory blow-up of one combination cannot take the others down: each runs in
`python -m surrogate_nmpc.bench.worker`, which writes the usual run records (`steps.jsonl`,
`summary.json`) into the combination's folder, and is stopped when it overruns its time limit or
its resident memory passes the memory limit (by default 85 % of the machine's, before the
operating system starts killing processes at random). The runner adds `bench.json` there, saying how the
combination ended; `--resume` relies on it to skip what is finished and continue the rest.
The bench holds the folder's `OutputLock` throughout, so a second bench on it is refused; a worker
dies with its bench (see `worker`), so none is left writing after the bench is gone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from ..assembly import check_experiment
from ..config import experiment_config
from ..errors import ConfigError, SurrogateNMPCError, UnavailablePluginError
from ..interrupts import interrupt_on_signals
from ..output_lock import LOCK_FILE, OutputLock
from ..paths import check_writable_dir
from ..progress import logger
from ..results import STEPS_FILE, SUMMARY_FILE, count_lines, read_json, write_json
from ..status import CaseState, RunEnd, run_end
from .matrix import BenchCase
from .worker import CASE_FILE

OUTCOME_FILE = "bench.json"
CASES_FILE = "cases.json"
LOG_FILE = "log.txt"
#: states after which --resume leaves a combination alone ("time limit" and "memory limit" too, unless the limit grew)
FINAL_STATES = (CaseState.COMPLETED, CaseState.FAILED)
POLL_S = 0.5
#: how long a worker asked to stop (SIGINT) may take to write its records before it is killed
STOP_GRACE_S = 10.0


def default_memory_limit_mb() -> float | None:
    """85 % of physical memory, or None where the platform does not say."""
    try:
        return 0.85 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20
    except (ValueError, OSError, AttributeError):
        return None


def resident_mb(pid: int) -> float | None:
    """A process's resident memory from /proc (None where there is no /proc, or it has ended)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def count_steps(case_dir: Path) -> int:
    return count_lines(case_dir / STEPS_FILE)


def _log_tail(case_dir: Path, lines: int = 3) -> str:
    try:
        text = (case_dir / LOG_FILE).read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except FileNotFoundError:
        return ""
    return " | ".join(text[-lines:])


class _Running:
    def __init__(
        self,
        case: BenchCase,
        case_dir: Path,
        n_steps: int,
        time_limit_s: float | None,
        memory_limit_mb: float | None,
    ):
        self.case, self.case_dir, self.n_steps, self.time_limit_s = case, case_dir, n_steps, time_limit_s
        self.memory_limit_mb = memory_limit_mb
        write_json(
            case_dir / CASE_FILE,
            {**case.model_dump(mode="json"), "time_limit_s": time_limit_s, "n_steps": n_steps},
        )
        self.log = (case_dir / LOG_FILE).open("a", encoding="utf-8")
        self.started = time.monotonic()
        self.started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.steps_before = count_steps(case_dir)
        self.killed_for_time = False
        self.killed_at_mb: float | None = None
        # stdin is a pipe that this process never writes: the worker ends when it closes (see worker)
        self.process = subprocess.Popen(
            [sys.executable, "-m", "surrogate_nmpc.bench.worker", str(case_dir)],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE,
            start_new_session=True,
        )

    def stop(self, grace_s: float) -> None:
        """SIGINT first (the run writes its summary), SIGKILL if it does not end within `grace_s`."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGINT)
            try:
                self.process.wait(grace_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()

    def outcome(self, interrupted: bool = False) -> dict:
        self.log.close()
        self.process.stdin.close()
        code = self.process.returncode
        ended, failure = run_end(read_json(self.case_dir / SUMMARY_FILE) or {})
        steps = count_steps(self.case_dir)
        if interrupted:
            state, message = CaseState.INTERRUPTED, "the bench was interrupted"
        elif self.killed_at_mb is not None:
            state, message = (
                CaseState.MEMORY_LIMIT,
                f"stopped at {self.killed_at_mb:.0f} MB resident (limit {self.memory_limit_mb:.0f} MB)",
            )
        elif self.killed_for_time:
            state, message = (
                CaseState.TIME_LIMIT,
                f"stopped after {self.time_limit_s:g} s (a solve overran the limit)",
            )
        elif code == 0 and ended is RunEnd.TIME_LIMIT:
            state, message = CaseState.TIME_LIMIT, f"reached its {self.time_limit_s:g} s limit between steps"
        elif code == 0 and steps >= self.n_steps:
            state, message = CaseState.COMPLETED, ""
        elif code == 2 or ended is RunEnd.FAILED:
            state, message = CaseState.FAILED, failure or _log_tail(self.case_dir)
        else:
            reason = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
            state, message = CaseState.CRASHED, f"{reason}: {_log_tail(self.case_dir)}"
        return {
            "id": self.case.id,
            "state": state,
            "message": message,
            "exit_code": code,
            "steps": steps,
            "n_steps": self.n_steps,
            "steps_this_run": steps - self.steps_before,
            "time_limit_s": self.time_limit_s,
            "memory_limit_mb": self.memory_limit_mb,
            "wall_s": round(time.monotonic() - self.started, 3),
            "started": self.started_at,
        }


def preflight(case: BenchCase, registry) -> tuple[int | None, str]:
    """(closed-loop steps, '') when the case can run here, (None, why not) when a component it needs
    is unavailable here; a case the matrix gets wrong (unknown name or option, incompatible parts,
    bad steps) is a ConfigError naming it, so that a bench refuses it before anything runs.
    Nothing is built."""
    try:
        config = experiment_config(case.experiment)
        checked = check_experiment(config, registry)
    except UnavailablePluginError as exc:
        return None, str(exc)
    except SurrogateNMPCError as exc:
        raise ConfigError(f"bench case {case.id!r}: {exc}") from None
    return config.steps or checked["plant"][1].n_steps, ""


def check_limits(jobs: int, time_limit_s: float | None, memory_limit_mb: float | None) -> None:
    """Refuse limits that would stop every combination at once (or, as 0 once did, mean no limit)."""
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1 (got {jobs})")
    for flag, value in (("--time-limit", time_limit_s), ("--memory-limit", memory_limit_mb)):
        if value is not None and not value > 0:
            raise ConfigError(f"{flag} must be more than 0 (got {value:g}); leave it out for the default")


def _holds_results(out_dir: Path) -> bool:
    return any(path.name != LOCK_FILE for path in out_dir.iterdir())


def finished_before(prior: dict | None, time_limit_s: float | None, memory_limit_mb: float | None) -> bool:
    """Whether --resume leaves a combination alone: it completed or failed, or a limit stopped it
    that is no larger now (a larger one runs it on from its last step)."""
    if prior is None:
        return False
    state = CaseState(prior["state"])
    if state is CaseState.TIME_LIMIT:
        return (time_limit_s or 0) <= (prior.get("time_limit_s") or 0)
    if state is CaseState.MEMORY_LIMIT:
        return (memory_limit_mb or 0) <= (prior.get("memory_limit_mb") or 0)
    return state in FINAL_STATES


def _merge_cases(out_dir: Path, cases: list[BenchCase]) -> None:
    """cases.json lists every case ever run into this folder (a resumed bench may select others)."""
    known = {c["id"]: c for c in read_json(out_dir / CASES_FILE) or []}
    for case in cases:
        known[case.id] = case.model_dump(mode="json")
    write_json(out_dir / CASES_FILE, list(known.values()))


def run_bench(
    cases: list[BenchCase],
    out_dir: str | Path,
    registry,
    *,
    resume: bool = False,
    jobs: int = 1,
    time_limit_s: float | None = None,
    kill_grace_s: float = 60.0,
    memory_limit_mb: float | None = None,
    progress: bool = True,
) -> dict[str, dict]:
    """Run `cases` into `out_dir` (one sub-folder each); returns each case's outcome by id.
    `memory_limit_mb` (default `default_memory_limit_mb()`) applies to each combination's process.
    Everything the arguments and the matrix get wrong is refused before anything is written."""
    out_dir = check_writable_dir(out_dir, "--out")
    check_limits(jobs, time_limit_s, memory_limit_mb)
    if memory_limit_mb is None:
        memory_limit_mb = default_memory_limit_mb()
    planned = [(case, *preflight(case, registry)) for case in cases]
    with OutputLock(out_dir, "bench folder"), interrupt_on_signals():
        if not resume and _holds_results(out_dir):
            raise ConfigError(
                f"{out_dir} already holds bench results: pass --resume to continue them, or choose another --out"
            )
        _merge_cases(out_dir, cases)
        outcomes: dict[str, dict] = {}
        pending = _still_to_run(planned, out_dir, outcomes, resume, time_limit_s, memory_limit_mb)
        if progress:
            logger.info(
                f"bench: {len(cases)} combinations into {out_dir}/{f' (resuming: {len(pending)} to run)' if resume else ''}"
            )
        bar = None
        if progress and pending:
            from ..progress import progress_bar

            bar = progress_bar(total=len(pending), unit="combination", desc="bench", dynamic_ncols=True)
        try:
            _Workers(out_dir, outcomes, memory_limit_mb, bar).run(pending, jobs, kill_grace_s)
        finally:
            if bar is not None:
                bar.close()
    return outcomes


def _still_to_run(
    planned, out_dir: Path, outcomes: dict, resume: bool, time_limit_s, memory_limit_mb
) -> list[tuple]:
    """The (case, steps, time limit) left to run; the outcomes of the others (finished before, or
    unavailable here) go into `outcomes`, and an unavailable one's into its folder too."""
    pending = []
    for case, n_steps, why_not in planned:
        case_dir = out_dir / case.id
        limit = time_limit_s or case.time_limit_s
        prior = read_json(case_dir / OUTCOME_FILE) if resume else None
        if finished_before(prior, limit, memory_limit_mb):
            outcomes[case.id] = prior
            continue
        case_dir.mkdir(exist_ok=True)
        if n_steps is None:
            outcomes[case.id] = {
                "id": case.id,
                "state": CaseState.UNAVAILABLE,
                "message": why_not,
                "steps": count_steps(case_dir),
            }
            write_json(case_dir / OUTCOME_FILE, outcomes[case.id])
            continue
        pending.append((case, n_steps, limit))
    return pending


class _Workers:
    """The worker processes of a bench: started up to `jobs` at a time, polled, stopped at their limits,
    and each one's outcome recorded (in `outcomes` and its `bench.json`) as it ends."""

    def __init__(self, out_dir: Path, outcomes: dict, memory_limit_mb: float | None, bar):
        self.out_dir, self.outcomes, self.memory_limit_mb, self.bar = out_dir, outcomes, memory_limit_mb, bar
        self.running: list[_Running] = []

    def run(self, pending: list[tuple], jobs: int, kill_grace_s: float) -> None:
        try:
            while pending or self.running:
                while pending and len(self.running) < jobs:
                    case, n_steps, limit = pending.pop(0)
                    self.running.append(
                        _Running(case, self.out_dir / case.id, n_steps, limit, self.memory_limit_mb)
                    )
                time.sleep(POLL_S)
                self._poll(kill_grace_s)
        except BaseException:  # an interrupt (SIGINT, SIGTERM, SIGHUP) or a failure of the bench itself
            stopped = list(self.running)
            for run in stopped:  # every worker stopped and recorded before anything else can go wrong
                run.stop(grace_s=STOP_GRACE_S)
            for run, outcome in [(run, self._record(run, interrupted=True)) for run in stopped]:
                self._announce(run, outcome)
            raise

    def _poll(self, kill_grace_s: float) -> None:
        for run in list(self.running):
            if run.process.poll() is not None:
                self._announce(run, self._record(run))
            elif run.time_limit_s and time.monotonic() - run.started > run.time_limit_s + kill_grace_s:
                run.killed_for_time = True
                run.stop(grace_s=STOP_GRACE_S)
                self._announce(run, self._record(run))
            elif (
                self.memory_limit_mb
                and (resident := resident_mb(run.process.pid) or 0) > self.memory_limit_mb
            ):
                run.killed_at_mb = resident
                run.stop(grace_s=0.0)
                self._announce(run, self._record(run))
        if self.bar is not None:
            status = ", ".join(f"{r.case.id} {count_steps(r.case_dir)}/{r.n_steps}" for r in self.running)
            if status != self.bar.postfix:
                self.bar.set_postfix_str(status)

    def _record(self, run: _Running, interrupted: bool = False) -> dict:
        outcome = run.outcome(interrupted)
        write_json(run.case_dir / OUTCOME_FILE, outcome)
        self.outcomes[run.case.id] = outcome
        self.running.remove(run)
        return outcome

    def _announce(self, run: _Running, outcome: dict) -> None:
        if self.bar is not None:
            self.bar.write(
                f"{run.case.id}: {outcome['state']} ({outcome['steps']}/{outcome['n_steps']} steps, "
                f"{outcome['wall_s']:.0f} s){' — ' + outcome['message'] if outcome['message'] else ''}",
                file=sys.stderr,
            )
            self.bar.update(1)
