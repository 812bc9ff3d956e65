"""A run's steps as `steps.jsonl` holds them: one `StepRecord` a line, read back as written (a last
line cut short by a kill is dropped)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import RecordError
from ..status import SolveStatus

STEPS_FILE = "steps.jsonl"


@dataclass
class StepRecord:
    """One closed-loop step, as one line of `steps.jsonl` holds it."""

    k: int
    t: float
    setpoint: list[float]
    x: list[list[float]]  # measured state at the start of step k, (fields, nodes)
    y: list[float]  # controlled outputs at the start of step k
    u: list[float]  # input applied during step k, in the plant's input order
    solve_time_s: float
    iterations: int | None  # None where the solver reported none (e.g. it refused to start)
    status: SolveStatus  # written as its value ("optimal", ...)
    objective: float | None
    fallback: str | None = None  # how the applied input was chosen when the solve failed
    message: str | None = None  # the solver's own word on a failed solve
    qp_time_s: float | None = None  # time in the solve's QPs (casadi-rti), else None
    full_solve_gap: float | None = None  # applied input's distance to a converged solve's, where asked

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> StepRecord:
        """A step as `steps.jsonl` holds it; a ValueError names what is wrong with it."""
        try:
            step = cls(**data)
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        try:
            step.status = SolveStatus(step.status)
        except ValueError:
            raise ValueError(f"unknown status {step.status!r}") from None
        return step


def count_lines(path: Path) -> int:
    """Complete lines of a file (0 when it is missing): how many steps a records file holds."""
    try:
        with path.open("rb") as fh:
            return sum(1 for line in fh if line.endswith(b"\n"))
    except FileNotFoundError:
        return 0


def read_step_lines(out_dir: str | Path) -> list[tuple[int, dict[str, Any]]]:
    """(line number, record) of each step of a run; a missing file is no steps, a last line cut short
    (a process killed while writing it) is dropped, and any other unreadable line is a RecordError."""
    path = Path(out_dir) / STEPS_FILE
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    lines = text.split("\n")
    steps = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines):  # no newline after it: written when the process was killed
                break
            raise RecordError(
                f"{path} line {i} is not valid JSON ({exc.msg} at column {exc.colno}); "
                "the records were altered after they were written"
            ) from None
        if not isinstance(data, dict):
            raise RecordError(f"{path} line {i} is not a step record (a JSON {type(data).__name__})")
        steps.append((i, data))
    return steps


def read_steps(out_dir: str | Path) -> list[dict[str, Any]]:
    """The step records of a run, as `read_step_lines` reads them."""
    return [data for _, data in read_step_lines(out_dir)]
