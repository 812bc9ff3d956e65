"""Closed-loop records: one JSON line per step, flushed as the step ends, and a summary per run.

Records are never lost to a second run: a folder that holds a run is continued (`resume`, only
with the configuration it was recorded with) or replaced (`overwrite`, and only once the new run
has recorded its first step), never written over by accident. Nor to a failed write: every file is
replaced whole (`safe_writes`), a step line is appended whole or not at all, and a full disk ends
the run as interrupted, with the steps that fitted kept and the summary saying so.
"""

from __future__ import annotations

import json
import math
import os
import statistics
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, DiskFullError, ExistingOutputError, RecordError
from .interfaces import KINDS
from .interrupts import deferred_interrupts
from .safe_writes import append_line, hold_room, write_text
from .status import RunEnd, SolveStatus, run_end

STEPS_FILE = "steps.jsonl"
SUMMARY_FILE = "summary.json"
DISK_FULL = "disk full"  # the reason of a run that a full disk interrupted
RESERVE_FILE = ".summary-room"  # disk held while a run writes, for its final summary (RunRecorder)


@dataclass
class StepRecord:
    k: int
    t: float
    setpoint: list[float]
    x: list[list[float]]  # measured state at the start of step k, (fields, nodes)
    y: list[float]  # controlled outputs at the start of step k
    u: list[float]  # input applied during step k, in the plant's input order
    solve_time_s: float
    iterations: int | None  # None where the solver reported none (e.g. it refused to start)
    status: str
    objective: float | None
    fallback: str | None = None  # how the applied input was chosen when the solve failed
    message: str | None = None  # the solver's own word on a failed solve


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def strict_json(data, **dump_options) -> str:
    """`data` as strict JSON: a NaN or infinite number is written as null (no value: an average of no
    steps, say), since `NaN` and `Infinity` are no JSON and strict parsers refuse them."""

    def finite(value):
        if isinstance(value, (np.ndarray, np.generic)):
            value = _json_default(value)
        if isinstance(value, float):
            return value if math.isfinite(value) else None
        if isinstance(value, dict):
            return {key: finite(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [finite(item) for item in value]
        return value

    return json.dumps(finite(data), allow_nan=False, default=_json_default, **dump_options)


class RunRecorder:
    """Writes `steps.jsonl` line by line and `summary.json` (via `summary_of(steps, ended)`) when the
    run starts, and again however it ends.

    A step is written, flushed and counted with interrupts deferred, so a SIGTERM can never leave a
    summary and a file that disagree. With `replace`, an earlier run in the folder stays untouched
    until the first new step is recorded (a run whose first solve fails has wiped nothing).
    `recorded` is what the summary on disk says (None until one was written).
    """

    def __init__(
        self,
        out_dir: str | Path,
        summary_of: Callable[..., dict],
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
        size = len(strict_json(summary))
        hold_room(self.out_dir / RESERVE_FILE, 4 * size + 2**16, least=2 * size + 2**13)

    def _write_summary(self, ended: RunEnd, failure: str | None = None, before_rename=None) -> dict:
        summary = self.summary_of(self.steps, ended, failure)
        write_json(self.out_dir / SUMMARY_FILE, summary, before_rename=before_rename)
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

    def finish(self, ended: RunEnd, failure: str | None = None) -> dict[str, Any]:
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
        write_steps_csv(self.out_dir, [asdict(s) for s in self.steps], summary.get("plant") or {})
        return summary

    def disk_full(self) -> DiskFullError:
        """The one line of a run a full disk stopped: the folder, the steps kept, what the summary says."""
        if self.recorded is None:
            kept = "nothing was recorded and the folder holds what it held before"
        else:
            kept = f"{len(self.steps)} steps kept in {STEPS_FILE}; the summary says {self.recorded}"
        return DiskFullError(f"disk full writing {self.out_dir}: {kept}")


def describe_run(out_dir: str | Path) -> str | None:
    """A one-line description of the run recorded in `out_dir` (None when it holds none)."""
    out_dir = Path(out_dir)
    if not ((out_dir / STEPS_FILE).exists() or (out_dir / SUMMARY_FILE).exists()):
        return None
    summary = read_json(out_dir / SUMMARY_FILE) or {}
    config = summary.get("config") or {}
    label = combination_label(config)
    steps = count_lines(out_dir / STEPS_FILE)
    total = f" of {config['steps']}" if isinstance(config.get("steps"), int) else ""
    end, failure = run_end(summary)
    ended = "no summary" if end is None else f"{end.value}: {failure}" if failure else end.value
    return f"{label or 'unknown configuration'}, {steps}{total} steps, {ended}"


def combination_label(resolved: dict) -> str:
    """'b1 / pinn / efe / casadi-ipopt / direct': the components of a resolved configuration, in kind order."""
    return " / ".join(
        resolved[k]["name"] for k in KINDS if isinstance(resolved.get(k), dict) and "name" in resolved[k]
    )


def count_lines(path: Path) -> int:
    """Complete lines of a file (0 when it is missing): how many steps a records file holds."""
    try:
        with path.open("rb") as fh:
            return sum(1 for line in fh if line.endswith(b"\n"))
    except FileNotFoundError:
        return 0


def _flatten(value, path: tuple[str, ...] = ()) -> dict[str, Any]:
    """Dotted key -> value of a resolved configuration, without what a resumed run may change: how
    many steps it runs (`steps`) and the version of the plugin a component comes from (`<kind>.origin`)."""
    if not isinstance(value, dict):
        return {".".join(path): value}
    out = {}
    for key, item in value.items():
        where = (*path, key)
        if where != ("steps",) and not (len(where) == 2 and key == "origin"):
            out.update(_flatten(item, where))
    return out


def config_differences(recorded: dict, current: dict, defaults: dict | None = None) -> list[str]:
    """'field: recorded X, now Y' for each setting in which two resolved configurations differ; an
    option the record lacks is no difference where it is now at its default (`defaults`, dotted
    keys): the component gained it after the run was recorded."""
    a, b = (
        _flatten(json.loads(strict_json(recorded))),
        _flatten(json.loads(strict_json(current))),  # as the record would hold it
    )
    defaults = _flatten(json.loads(strict_json(defaults or {})))
    return [
        f"{key}: recorded {a.get(key, '(unset)')!r}, now {b.get(key, '(unset)')!r}"
        for key in sorted(set(a) | set(b))
        if a.get(key, "(unset)") != b.get(key, "(unset)")
        and not (key not in a and key in defaults and b[key] == defaults[key])
    ]


def prepare_run_folder(
    out_dir: str | Path,
    resolved: dict,
    resume: bool = False,
    overwrite: bool = False,
    defaults: dict | None = None,
    also_writes: tuple[str, ...] = (),
) -> list[StepRecord]:
    """The steps a run into `out_dir` continues from; refuses to write over a recorded run unless
    told how (`resume`: continue it, only with the same configuration; `overwrite`: replace it).
    A folder with no run recorded but with a file the run would write there (`steps.csv`, or one of
    `also_writes`: the figures of `run --plot`) is refused too unless `overwrite`: that file is not
    the run's to replace."""
    if resume and overwrite:
        raise ConfigError(
            "--resume continues the run in the folder and --overwrite replaces it: give one of them"
        )
    out_dir = Path(out_dir)
    existing = describe_run(out_dir)
    if overwrite:
        return []
    if existing is None:
        if held := [name for name in (STEPS_CSV, *also_writes) if (out_dir / name).exists()]:
            raise ExistingOutputError(f"{out_dir} already holds {', '.join(held)} (no run recorded)")
        return []
    if not resume:
        raise ExistingOutputError(f"{out_dir} already holds a run ({existing})", resume="continue it")
    summary = read_json(out_dir / SUMMARY_FILE)
    if summary is None and not read_step_lines(out_dir):
        return []  # a steps file with no complete step and no summary: nothing was recorded
    if not isinstance(summary, dict) or not isinstance(summary.get("config"), dict):
        raise RecordError(
            f"cannot resume {out_dir}: its {SUMMARY_FILE} is missing or unreadable, so the configuration "
            "of its steps is unknown; --overwrite replaces the run"
        )
    differences = config_differences(summary["config"], resolved, defaults)
    if differences:
        raise ConfigError(
            f"cannot resume {out_dir}: it was recorded with another configuration ({'; '.join(differences)}); "
            "resume with the same settings, or --overwrite to replace it"
        )
    steps = []
    for line_no, data in read_step_lines(out_dir):
        try:
            step = StepRecord(**data)
        except TypeError as exc:
            raise RecordError(f"{out_dir / STEPS_FILE} line {line_no} is not a step record ({exc})") from None
        if step.k != len(steps):
            raise RecordError(
                f"{out_dir / STEPS_FILE} line {line_no} records step {step.k} where step {len(steps)} was expected"
            )
        steps.append(step)
    return steps


def record_build_failure(out_dir: str | Path, summary: dict | None) -> bool:
    """Write the summary of a run that failed to build (`ProblemTooLargeError.summary`) into `out_dir`,
    unless the folder holds recorded steps (a run resumed or replaced keeps its records). Returns
    whether it was written."""
    out_dir = Path(out_dir)
    if summary is None or count_lines(out_dir / STEPS_FILE):
        return False
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / SUMMARY_FILE, summary)
    return True


def write_json(path: Path, data, before_rename=None) -> None:
    """Write a JSON file whole or not at all (a reader never sees half of it, a kill or a full disk
    leaves the old one), as strict JSON; `before_rename` as `safe_writes.write_files` takes it."""
    write_text(path, strict_json(data, indent=2) + "\n", before_rename=before_rename)


def read_json(path: Path):
    """A JSON file's contents, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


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


def summarize(steps: list[StepRecord], output_names, dt: float, monitored=()) -> dict[str, Any]:
    """Timing and tracking figures of a run (first solve apart: it has no warm start).

    `monitored` outputs (weight 0: recorded, not tracked) get no ISE: their distance to a setpoint
    the controller never aims at is no tracking error."""
    times = [s.solve_time_s for s in steps]
    later = times[1:]
    ise = {name: 0.0 for name in output_names if name not in monitored}
    for s in steps:
        for name, y, sp in zip(output_names, s.y, s.setpoint):
            if name in ise:
                ise[name] += (y - sp) ** 2 * dt
    nan = math.nan
    return {
        "n_steps": len(steps),
        "n_failed": sum(1 for s in steps if not SolveStatus(s.status).success),
        "solve_time_first_s": times[0] if times else nan,
        "solve_time_avg_s": statistics.fmean(later) if later else nan,
        "solve_time_median_s": statistics.median(later) if later else nan,
        "solve_time_max_s": max(times) if times else nan,
        "iterations_avg": statistics.fmean(counts)
        if (counts := [s.iterations for s in steps if s.iterations is not None])
        else nan,
        "ise": ise,
        "monitored_outputs": [name for name in output_names if name in monitored],
    }


# --- provenance -------------------------------------------------------------------------------

#: the distributions whose versions a summary records (those installed; none is imported to read it)
PROVENANCE_PACKAGES = ("numpy", "scipy", "torch", "casadi", "pyomo", "omlt", "onnxruntime", "cyipopt")


def _cpu_model() -> str | None:
    """The CPU's model name (Linux's /proc/cpuinfo, else `platform.processor()`)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def provenance(solver: dict | None = None) -> dict[str, Any]:
    """What produced a run: versions (library, Python, the installed numerical packages, Ipopt as the
    run's solver reported it), the machine and the command line. Versions are read with
    `importlib.metadata`, so no heavy module is imported for them."""
    import os
    import platform
    import sys
    from importlib import metadata

    from .version import __version__

    packages = {}
    for name in PROVENANCE_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    solver = solver or {}
    return {
        "surrogate_nmpc": __version__,
        "python": platform.python_version(),
        "packages": packages,
        "ipopt": solver.get("ipopt_version"),
        "machine": {
            "platform": platform.platform(),
            "cores": os.cpu_count(),
            "cpu": _cpu_model(),
        },
        "command": list(sys.argv),
    }


# --- records for analysis -------------------------------------------------------------------------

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
