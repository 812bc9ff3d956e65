"""Writing a run's records: one JSON line per step, flushed as the step ends, and a summary per run.

Records are never lost to a failed write: every file is replaced whole (`safe_writes`), a step line
is appended whole or not at all, and a full disk ends the run as interrupted, with the steps that
fitted kept and the summary saying so. A replacing run (`overwrite`) touches the earlier run only
once it has recorded its first step (`run_folder` decides whether a folder may be written).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from ..errors import DiskFullError
from ..interrupts import deferred_interrupts
from ..safe_writes import append_line, hold_room
from ..status import RunEnd
from .json_files import strict_json, write_json
from .steps import STEPS_FILE, StepRecord
from .steps_csv import write_steps_csv
from .summary import SUMMARY_FILE, RunSummary

DISK_FULL = "disk full"  # the reason of a run that a full disk interrupted
RESERVE_FILE = ".summary-room"  # disk held while a run writes, for its final summary (RunRecorder)


class RunRecorder:
    """Writes `steps.jsonl` line by line and `summary.json` (via `summary_of(steps, ended, failure)`)
    when the run starts, and again however it ends.

    A step is written, flushed and counted with interrupts deferred, so a SIGTERM can never leave a
    summary and a file that disagree. With `replace`, an earlier run in the folder stays untouched
    until the first new step is recorded (a run whose first solve fails has wiped nothing).
    `recorded` is what the summary on disk says (None until one was written).
    """

    def __init__(
        self,
        out_dir: str | Path,
        summary_of: Callable[[list[StepRecord], RunEnd, str | None], RunSummary],
        previous: list[StepRecord] = (),
        replace: bool = False,
    ):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.summary_of = summary_of
        self.steps: list[StepRecord] = []
        self.recorded: str | None = None
        self._previous = list(previous)
        self._replace = replace
        self._fd: int | None = None
        if not replace:
            self._open()

    def _open(self) -> None:
        """Open `steps.jsonl` for the new steps, in an order that a kill at any moment leaves readable.

        A resumed run's steps stay where they are (only a line cut short by a kill is cut off). A new
        or replacing run writes its own summary, removing the earlier steps just before it takes the
        place of the earlier summary, then starts the steps file: the folder never holds steps without
        a summary, nor steps beside another run's, and a summary that cannot be written (a full disk)
        leaves the earlier run as it was."""
        steps_path = self.out_dir / STEPS_FILE
        if self._previous:
            with steps_path.open("rb+") as fh:
                fh.truncate(fh.read().rfind(b"\n") + 1)
            self.steps = list(self._previous)
            summary = self._write_summary(RunEnd.RUNNING, before_rename=None)
            flags = os.O_APPEND
        else:
            summary = self._write_summary(
                RunEnd.RUNNING, before_rename=lambda: steps_path.unlink(missing_ok=True)
            )
            flags = os.O_APPEND | os.O_CREAT | os.O_TRUNC
        self._fd = os.open(steps_path, os.O_WRONLY | flags | getattr(os, "O_BINARY", 0), 0o666)
        # room for the final summary, given up for it when the disk fills: the run still says how it ended
        size = len(strict_json(summary.as_dict()))
        hold_room(self.out_dir / RESERVE_FILE, 4 * size + 2**16, least=2 * size + 2**13)

    def _write_summary(self, ended: RunEnd, failure: str | None = None, before_rename=None) -> RunSummary:
        summary = self.summary_of(self.steps, ended, failure)
        write_json(self.out_dir / SUMMARY_FILE, summary.as_dict(), before_rename=before_rename)
        self.recorded = f"{ended}: {failure}" if failure else str(ended)
        return summary

    def _write(self, step: StepRecord) -> None:
        line = (strict_json(asdict(step)) + "\n").encode("utf-8")
        with deferred_interrupts():
            append_line(self._fd, self.out_dir / STEPS_FILE, line)
            self.steps.append(step)

    def record(self, step: StepRecord) -> None:
        if self._fd is None:
            self._open()
        self._write(step)

    def finish(self, ended: RunEnd, failure: str | None = None) -> RunSummary:
        """Close the steps file and write the final summary and `steps.csv` (not when nothing replaced
        the earlier run)."""
        if self._fd is None:
            return self.summary_of(self.steps, ended, failure)
        os.close(self._fd)
        self._fd = None
        reserve = self.out_dir / RESERVE_FILE
        try:
            summary = self._write_summary(ended, failure)
        except DiskFullError:  # the room held for it is given up, and the summary written there
            reserve.unlink(missing_ok=True)
            summary = self._write_summary(ended, failure)
        reserve.unlink(missing_ok=True)
        write_steps_csv(self.out_dir, [asdict(s) for s in self.steps], summary.plant)
        return summary

    def disk_full(self) -> DiskFullError:
        """The one line of a run a full disk stopped: the folder, the steps kept, what the summary says."""
        if self.recorded is None:
            kept = "nothing was recorded and the folder holds what it held before"
        else:
            kept = f"{len(self.steps)} steps kept in {STEPS_FILE}; the summary says {self.recorded}"
        return DiskFullError(f"disk full writing {self.out_dir}: {kept}")
