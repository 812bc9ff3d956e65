"""Closed-loop records: one JSON line per step, flushed as the step ends, and a summary per run."""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

STEPS_FILE = "steps.jsonl"
SUMMARY_FILE = "summary.json"


@dataclass
class StepRecord:
    k: int
    t: float
    setpoint: list[float]
    x: list[list[float]]  # measured state at the start of step k, (fields, nodes)
    y: list[float]  # controlled outputs at the start of step k
    u: list[float]  # input applied during step k, in the plant's input order
    solve_time_s: float
    iterations: int
    status: str
    objective: float | None
    fallback: str | None = None  # how the applied input was chosen when the solve failed


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


class RunRecorder:
    """Writes `steps.jsonl` line by line; the summary is rewritten at the end, also after an error."""

    def __init__(self, out_dir: str | Path, previous: list[StepRecord] = ()):
        """Start `steps.jsonl` afresh with the `previous` steps (those of a run being resumed) in it."""
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.steps: list[StepRecord] = []
        self._fh = (self.out_dir / STEPS_FILE).open("w", encoding="utf-8")
        for step in previous:
            self.record(step)

    def record(self, step: StepRecord) -> None:
        self.steps.append(step)
        self._fh.write(json.dumps(asdict(step), default=_json_default) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def write_summary(self, summary: dict[str, Any]) -> Path:
        path = self.out_dir / SUMMARY_FILE
        write_json(path, summary)
        return path


def write_json(path: Path, data) -> None:
    """Write a JSON file whole or not at all (a reader never sees half of it, a kill leaves the old one)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")
    tmp.replace(path)


def read_json(path: Path):
    """A JSON file's contents, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_steps(out_dir: str | Path, tolerate_truncation: bool = False) -> list[dict[str, Any]]:
    """The step records of a run. With `tolerate_truncation`, a missing file is no steps and a last
    line cut short (a process killed while writing it) is dropped."""
    path = Path(out_dir) / STEPS_FILE
    if tolerate_truncation and not path.exists():
        return []
    lines = [line for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    steps = []
    for i, line in enumerate(lines):
        try:
            steps.append(json.loads(line))
        except json.JSONDecodeError:
            if tolerate_truncation and i == len(lines) - 1:
                break
            raise
    return steps


def summarize(steps: list[StepRecord], output_names, dt: float) -> dict[str, Any]:
    """Timing and tracking figures of a run (first solve apart: it has no warm start)."""
    times = [s.solve_time_s for s in steps]
    later = times[1:]
    ise = {name: 0.0 for name in output_names}
    for s in steps:
        for name, y, sp in zip(output_names, s.y, s.setpoint):
            ise[name] += (y - sp) ** 2 * dt
    nan = math.nan
    return {
        "n_steps": len(steps),
        "n_failed": sum(1 for s in steps if s.status not in ("optimal", "acceptable")),
        "solve_time_first_s": times[0] if times else nan,
        "solve_time_avg_s": statistics.fmean(later) if later else nan,
        "solve_time_median_s": statistics.median(later) if later else nan,
        "solve_time_max_s": max(times) if times else nan,
        "iterations_avg": statistics.fmean(s.iterations for s in steps) if steps else nan,
        "ise": ise,
    }
