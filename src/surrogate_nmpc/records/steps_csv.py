"""A run's steps as flat columns (`steps.csv`, and the rows of `load_run`): one scalar per cell."""

from __future__ import annotations

from pathlib import Path

from ..safe_writes import write_text

STEPS_CSV = "steps.csv"


def step_columns(plant: dict, n_outputs: int, n_inputs: int) -> list[str]:
    """Flat column names of a step: `y:<output>`, `setpoint:<output>`, `u:<input>` (positions where the
    summary names none)."""
    outputs = list(plant.get("outputs") or [str(i) for i in range(n_outputs)])
    inputs = list(plant.get("inputs") or [str(i) for i in range(n_inputs)])
    return (
        ["k", "t"]
        + [f"y:{name}" for name in outputs]
        + [f"setpoint:{name}" for name in outputs]
        + [f"u:{name}" for name in inputs]
        + ["solve_time_s", "iterations", "status", "objective", "fallback", "message"]
        + ["qp_time_s", "full_solve_gap"]
    )


def flat_steps(steps: list[dict], plant: dict) -> tuple[list[str], list[list]]:
    """(columns, rows) of a run's steps, one scalar per cell (the state `x` is left to the JSONL)."""
    first = steps[0] if steps else {"y": [], "u": []}
    columns = step_columns(plant, len(first["y"]), len(first["u"]))
    rows = [
        [s["k"], s["t"], *s["y"], *s["setpoint"], *s["u"]]
        + [
            s["solve_time_s"],
            s["iterations"],
            s["status"],
            s["objective"],
            s.get("fallback"),
            s.get("message"),
            s.get("qp_time_s"),
            s.get("full_solve_gap"),
        ]
        for s in steps
    ]
    return columns, rows


def write_steps_csv(out_dir: str | Path, steps: list[dict], plant: dict) -> Path:
    """Write `steps.csv` beside `steps.jsonl`: the same steps as flat columns, for spreadsheets."""
    import csv
    import io

    path = Path(out_dir) / STEPS_CSV
    columns, rows = flat_steps(steps, plant)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    write_text(path, buffer.getvalue())
    return path
