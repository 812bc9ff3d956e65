"""Records for analysis: a run's steps as a pandas DataFrame (pandas is the `analysis` extra)."""

from __future__ import annotations

from pathlib import Path

from ..errors import RecordError
from .json_files import read_json
from .steps import STEPS_FILE, read_steps
from .steps_csv import flat_steps
from .summary import SUMMARY_FILE


def pandas_or_say_so():
    """pandas, or a one-line ImportError saying how to install it (the `analysis` extra)."""
    try:
        import pandas
    except ImportError:
        raise ImportError(
            "load_run and load_bench need pandas: pip install 'surrogate-nmpc[analysis]'"
        ) from None
    return pandas


def run_folder(path: str | Path) -> Path:
    """`path` as a Path, refused in one line where it is a file: runs are read from their folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        hint = f" (this file's folder, {path.parent})" if path.name in (STEPS_FILE, SUMMARY_FILE) else ""
        raise RecordError(
            f"{path} is a file, not a run folder: give the folder that holds {STEPS_FILE} and {SUMMARY_FILE}{hint}"
        )
    return path


def load_run(out_dir: str | Path):
    """The steps of the run recorded in `out_dir` as a pandas DataFrame, one row per step: `k`, `t`,
    `y:<output>`, `setpoint:<output>`, `u:<input>`, `solve_time_s`, `iterations`, `status`,
    `objective`, `fallback`, `message` and `x` (the measured state, fields x nodes, as nested lists).
    The run's summary is `df.attrs["summary"]`. Needs pandas (`pip install 'surrogate-nmpc[analysis]'`)."""
    pd = pandas_or_say_so()
    out_dir = run_folder(out_dir)
    summary = read_json(out_dir / SUMMARY_FILE)
    steps = read_steps(out_dir)
    if summary is None and not steps:
        raise RecordError(f"{out_dir} holds no run ({STEPS_FILE} and {SUMMARY_FILE} are missing)")
    summary = summary or {}
    columns, rows = flat_steps(steps, summary.get("plant") or {})
    frame = pd.DataFrame(rows, columns=columns)
    frame["x"] = [s["x"] for s in steps]
    frame.attrs["summary"] = summary
    return frame
