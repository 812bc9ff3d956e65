"""One bench combination in a process of its own, watched: stopped at its time and memory limits,
and its outcome (`bench.json`) recorded as it ends; the same on this machine (`--executor local`)
and on a Dask worker (`dask_executor`).

A crash, hang or memory blow-up of one combination cannot take the others down: each runs in
`python -m surrogate_nmpc.bench.worker`, which writes the usual run records (`steps.jsonl`,
`summary.json`) into the combination's folder, and is stopped when it overruns its time limit or
its resident memory passes the memory limit (by default 85 % of the machine's, before the
operating system starts killing processes at random). A worker dies with its bench (see `worker`),
so none is left writing after the bench is gone.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

from ..memory import memory_limit_bytes, resident_mb
from ..records.json_files import read_json, write_json
from ..records.steps import STEPS_FILE, count_lines
from ..records.summary import SUMMARY_FILE
from ..status import CaseState, RunEnd, run_end
from .matrix import BenchCase
from .worker import CASE_FILE

OUTCOME_FILE = "bench.json"
LOG_FILE = "log.txt"
POLL_S = 0.5
#: how long a worker asked to stop (SIGINT) may take to write its records before it is killed
STOP_GRACE_S = 10.0


def default_memory_limit_mb() -> float | None:
    """85 % of the memory this process's group may hold (`memory.memory_limit_bytes`: a container's or
    batch job's limit, else the physical memory), or None where the platform does not say."""
    limit = memory_limit_bytes()
    return None if limit is None else 0.85 * limit / 2**20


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
        elif code == 0 and steps >= self.n_steps:  # its failed solves, if any, in the message
            state, message = CaseState.COMPLETED, failure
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
            "host": socket.gethostname(),
        }


class Workers:
    """The worker processes of a bench: started up to `jobs` at a time, polled, stopped at their limits,
    and each one's outcome recorded (in `outcomes` and its `bench.json`) as it ends. `on_poll`, called
    with the running ones after each poll, may raise to stop them all (a Dask worker told to stop)."""

    def __init__(
        self,
        out_dir: Path,
        outcomes: dict,
        memory_limit_mb: float | None,
        bar,
        on_poll: Callable[[list[_Running]], None] | None = None,
    ):
        self.out_dir, self.outcomes, self.memory_limit_mb, self.bar = out_dir, outcomes, memory_limit_mb, bar
        self.on_poll = on_poll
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
            for outcome in [self._record(run, interrupted=True) for run in stopped]:
                announce(self.bar, outcome)
            raise

    def _poll(self, kill_grace_s: float) -> None:
        for run in list(self.running):
            if run.process.poll() is not None:
                announce(self.bar, self._record(run))
            elif run.time_limit_s and time.monotonic() - run.started > run.time_limit_s + kill_grace_s:
                run.killed_for_time = True
                run.stop(grace_s=STOP_GRACE_S)
                announce(self.bar, self._record(run))
            elif (
                self.memory_limit_mb
                and (resident := resident_mb(run.process.pid) or 0) > self.memory_limit_mb
            ):
                run.killed_at_mb = resident
                run.stop(grace_s=0.0)
                announce(self.bar, self._record(run))
        show_running(self.bar, [(r.case.id, count_steps(r.case_dir), r.n_steps) for r in self.running])
        if self.on_poll is not None:
            self.on_poll(self.running)

    def _record(self, run: _Running, interrupted: bool = False) -> dict:
        outcome = run.outcome(interrupted)
        write_json(run.case_dir / OUTCOME_FILE, outcome)
        self.outcomes[run.case.id] = outcome
        self.running.remove(run)
        return outcome


def show_running(bar, running: list[tuple[str, int, int]]) -> None:
    """The progress bar's note of the combinations running: (id, steps done, steps) each."""
    if bar is not None:
        status = ", ".join(f"{id} {steps}/{n_steps}" for id, steps, n_steps in running)
        if status != bar.postfix:
            bar.set_postfix_str(status)


def announce(bar, outcome: dict) -> None:
    """One line on the progress bar as a combination ends, how it ended."""
    if bar is not None:
        wall = "" if outcome.get("wall_s") is None else f", {outcome['wall_s']:.0f} s"
        bar.write(
            f"{outcome['id']}: {outcome['state']} ({outcome['steps']}/{outcome['n_steps']} steps{wall})"
            f"{' — ' + outcome['message'] if outcome['message'] else ''}",
            file=sys.stderr,
        )
        bar.update(1)
