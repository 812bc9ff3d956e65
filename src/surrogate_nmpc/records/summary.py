"""A run's summary (`summary.json`): one typed `RunSummary`, built in one place (`run_summary`) for a
run that ran and for one whose problem could not be built, and the statistics it reports."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from ..memory import peak_rss_mb
from ..status import RunEnd
from .provenance import provenance

if TYPE_CHECKING:
    from ..interfaces import Plant
    from .steps import StepRecord

SUMMARY_FILE = "summary.json"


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
        "n_failed": sum(1 for s in steps if not s.status.success),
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


@dataclass(frozen=True)
class RunSummary:
    """What `summary.json` holds, in its order (docs/configuration.md says what each field means)."""

    config: dict[str, Any]
    completed: RunEnd
    failure: str | None
    n_variables: int | None
    n_constraints: int | None
    build_time_s: float
    peak_rss_mb: float | None
    n_steps: int
    n_failed: int
    solve_time_first_s: float
    solve_time_avg_s: float
    solve_time_median_s: float
    solve_time_max_s: float
    iterations_avg: float
    ise: dict[str, float]
    monitored_outputs: list[str]
    final_state: list | None
    """The state after the last step, at `final_t` = n_steps * dt (`steps.jsonl` holds each step's
    state at its start); None while running, or where the last step's plant simulation failed."""
    final_t: float | None
    solver: dict[str, Any]
    network: dict[str, Any] | None
    """What was checked and done to a surrogate network: `bind`, its one-step check against the plant;
    `embedding`, how the embedding wrote it (a smoothed ReLU network's sharpness and its measured and
    bounded difference); None for a run without a surrogate."""
    provenance: dict[str, Any]
    plant: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        """The summary as `summary.json` holds it (and `ClosedLoop.run` returns it)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def failed_solves(steps: list[StepRecord]) -> str | None:
    """What a run that went through its steps says of its failed solves: how many of how many, and
    their statuses; None when every solve succeeded. A run whose solves failed still ran every step
    (the controller held its input), so its summary and last line say this beside `completed`."""
    failed = [s.status for s in steps if not s.status.success]
    if not failed:
        return None
    counts = ", ".join(f"{status} x{failed.count(status)}" for status in dict.fromkeys(failed))
    held = "every step's" if len(failed) == len(steps) else "those steps'"
    return (
        f"{len(failed)} of {len(steps)} solves failed ({counts}); {held} input was the controller's fallback"
    )


def monitored_outputs(plant: Plant) -> list[str]:
    """Outputs with tracking weight 0: recorded, not tracked."""
    weights = np.asarray(plant.output_weights(), dtype=float)
    return [name for name, w in zip(plant.OUTPUTS, weights) if w == 0]


def run_summary(
    config: dict[str, Any],
    plant: Plant,
    steps: list[StepRecord],
    ended: RunEnd,
    failure: str | None = None,
    *,
    build_time_s: float,
    n_variables: int | None = None,
    n_constraints: int | None = None,
    final_state: list | None = None,
    solver: dict[str, Any] | None = None,
    network: dict[str, Any] | None = None,
) -> RunSummary:
    """The summary of a run of `plant` with the resolved `config`: these steps and this ending. A run
    whose problem could not be built has no steps, no sizes and no solver."""
    monitored = monitored_outputs(plant)
    solver = solver or {}
    return RunSummary(
        config=config,
        completed=ended,
        failure=failure if failure is not None or ended is not RunEnd.COMPLETED else failed_solves(steps),
        n_variables=n_variables,
        n_constraints=n_constraints,
        build_time_s=build_time_s,
        peak_rss_mb=peak_rss_mb(),
        **summarize(steps, plant.OUTPUTS, plant.config.dt, monitored),
        final_state=final_state,
        final_t=len(steps) * plant.config.dt if final_state is not None else None,
        solver=solver,
        network=network,
        provenance=provenance(solver),
        plant={
            "fields": list(plant.FIELDS),
            "inputs": list(plant.INPUTS),
            "outputs": list(plant.OUTPUTS),
            "output_weights": np.asarray(plant.output_weights(), dtype=float).tolist(),
            "monitored_outputs": monitored,
            "units": plant.UNITS,
            "state_bounds": [b.tolist() for b in plant.state_bounds()],
            "input_bounds": [b.tolist() for b in plant.input_bounds()],
        },
    )
