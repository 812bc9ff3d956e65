"""What a run folder may hold, and what a new run does with one: a folder that holds a run is continued
(`resume`, only with the configuration it was recorded with) or replaced (`overwrite`), never
written over by accident."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import ConfigError, ExistingOutputError, RecordError
from ..interfaces import KINDS
from ..status import run_end
from .json_files import read_json, strict_json, write_json
from .steps import STEPS_FILE, StepRecord, count_lines, read_step_lines
from .steps_csv import STEPS_CSV
from .summary import SUMMARY_FILE, RunSummary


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
            "resume (--resume) continues the run in the folder and overwrite (--overwrite) replaces it: give one of them"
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
            "of its steps is unknown; overwrite=True (--overwrite) replaces the run"
        )
    differences = config_differences(summary["config"], resolved, defaults)
    if differences:
        raise ConfigError(
            f"cannot resume {out_dir}: it was recorded with another configuration ({'; '.join(differences)}); "
            "resume with the same settings, or overwrite=True (--overwrite) to replace it"
        )
    steps = []
    for line_no, data in read_step_lines(out_dir):
        try:
            step = StepRecord.from_json(data)
        except ValueError as exc:
            raise RecordError(f"{out_dir / STEPS_FILE} line {line_no} is not a step record ({exc})") from None
        if step.k != len(steps):
            raise RecordError(
                f"{out_dir / STEPS_FILE} line {line_no} records step {step.k} where step {len(steps)} was expected"
            )
        steps.append(step)
    return steps


def record_build_failure(out_dir: str | Path, summary: RunSummary) -> bool:
    """Write the summary of a run whose problem could not be built into `out_dir`, unless the folder
    holds recorded steps (a run resumed or replaced keeps its records). Returns whether it was written."""
    out_dir = Path(out_dir)
    if count_lines(out_dir / STEPS_FILE):
        return False
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / SUMMARY_FILE, summary.as_dict())
    return True
