"""How the cost grows: the rows, curves and fitted slopes of a bench's `[[sweep]]` cases, from its
records alone (`report` writes the files from them).

`scaling.csv` and `scaling.md` hold one row per swept case (its combination, the option and its
value, problem size, solve times, iterations, build time, peak memory, and how it ended, so that a case that
could not be built at a value is a row with the reason); `scaling.md` adds each combination's fitted
slope. `scaling_<plant>_<option>.png` draws the average solve time against the value on log-log axes,
one line per combination. The slope is the least-squares slope of log(avg solve) on log(value) over
the combination's cases with an average solve time (see `measured`): 1 means the time grows in proportion to the value, 2 with its square.
"""

from __future__ import annotations

import math

import numpy as np

from ..status import CaseState

SCALING_COLUMNS = (
    ("combination", "combination"),
    ("parameter", "parameter"),
    ("value", "value"),
    ("variables", "variables"),
    ("constraints", "constraints"),
    ("avg_s", "avg s/solve"),
    ("first_s", "first solve s"),
    ("iterations", "iterations/solve"),
    ("build_s", "build s"),
    ("peak_rss_mb", "peak MB"),
    ("steps", "steps"),
    ("state", "state"),
)


def scaling_rows(records) -> list[dict]:
    """One row per swept case of a bench's records (`report.BenchRecords`), each its table row with the
    sweep's columns, curve by curve in the bench's order and by value along each; a case that is also
    another sweep's point (`SweepPoint.also`) is a row of that curve too, its message naming the case.
    Empty when the bench has no sweep."""
    rows = []
    for rec in records:
        point = rec.case.sweep
        if point is None:
            continue
        row = {**rec.row(), "constraints": rec.summary.get("n_constraints"), "own": True}
        for at in (point, *point.also):
            rows.append({**row, "combination": at.combination, "parameter": at.parameter, "value": at.value})
        for shared in rows[len(rows) - len(point.also) :]:
            same = f"the {_option(point.parameter)} = {point.value} case of its sweep"
            shared.update(own=False, message="; ".join(filter(None, (same, row["message"]))))
    order = list(dict.fromkeys(_curve(r) for r in rows if r["own"]))
    rows.sort(key=lambda r: (order.index(_curve(r)), _numeric(r["value"])))
    return rows


def _option(parameter: str) -> str:
    return parameter.rpartition(".")[2]


def _curve(row: dict) -> tuple:
    return row["benchmark"], row["parameter"], row["combination"]


def _numeric(value) -> float:
    """A value's place along its curve: numbers by size, any other value where the bench put it."""
    return value if isinstance(value, int | float) and not isinstance(value, bool) else 0.0


def markdown_shared(rows: list[dict]) -> str:
    """The note under scaling.md's table naming the rows that are another sweep's case ('' if none)."""
    shared = [r for r in rows if not r["own"]]
    if not shared:
        return ""
    listed = "; ".join(
        f"{r['combination']} at {_option(r['parameter'])} = {r['value']}: {r['message'].split(';')[0]}"
        for r in shared
    )
    return f"Rows that are the same run as a case of another sweep (run once, drawn on both curves): {listed}.\n\n"


def fitted_slope(values, times) -> float:
    """The least-squares slope of log(time) on log(value); NaN with fewer than two distinct values."""
    points = [(v, t) for v, t in zip(values, times) if v > 0 and t > 0 and math.isfinite(t)]
    if len({v for v, _ in points}) < 2:
        return math.nan
    x, y = np.log([v for v, _ in points]), np.log([t for _, t in points])
    return float(np.polyfit(x, y, 1)[0])


def measured(rows: list[dict]) -> list[dict]:
    """The rows a curve is drawn and fitted through: a numeric value and an average solve time, so at
    least two steps (the average leaves out the first solve). A case its time limit stopped after two
    steps counts: its solves are as long as a completed case's would be (`stopped_early` marks it)."""
    return [
        r
        for r in rows
        if isinstance(r["value"], int | float)
        and not isinstance(r["value"], bool)
        and isinstance(r["avg_s"], float)
        and math.isfinite(r["avg_s"])
    ]


def stopped_early(row: dict) -> bool:
    return CaseState(row["state"]) is not CaseState.COMPLETED


def curves(rows: list[dict]) -> dict[tuple, dict[str, list[dict]]]:
    """{(plant, parameter): {combination: its rows}}, in the bench's order."""
    curves: dict[tuple, dict[str, list[dict]]] = {}
    for row in rows:
        group = curves.setdefault((row["benchmark"], row["parameter"]), {})
        group.setdefault(row["combination"], []).append(row)
    return curves


def slopes(rows: list[dict]) -> list[dict]:
    """Each combination's fitted slopes of the average and the first solve, per plant and parameter."""
    fitted = []
    for (plant, parameter), group in curves(rows).items():
        for combination, own in group.items():
            done = measured(own)
            values = [r["value"] for r in done]
            fitted.append(
                {
                    "benchmark": plant,
                    "parameter": parameter,
                    "combination": combination,
                    "values": ", ".join(str(v) for v in values) or "none measured",
                    "avg_slope": fitted_slope(values, [r["avg_s"] for r in done]),
                    "first_slope": fitted_slope(values, [r["first_s"] for r in done]),
                }
            )
    return fitted


def slope_cell(value: float) -> str:
    return "" if math.isnan(value) else f"{value:.2f}"


def markdown_slopes(rows: list[dict]) -> str:
    """The table of `slopes`, under the one-row-per-case table in scaling.md."""
    lines = [
        "Fitted slopes (least squares of log solve time on log value, over the cases with an average solve time; "
        "a case stopped early by its time limit counts where it has one):",
        "",
        "| benchmark | parameter | combination | values fitted | avg slope | first-solve slope |",
        "|---|---|---|---|---|---|",
    ]
    for s in slopes(rows):
        lines.append(
            f"| {s['benchmark']} | {s['parameter']} | {s['combination']} | {s['values']} | "
            f"{slope_cell(s['avg_slope'])} | {slope_cell(s['first_slope'])} |"
        )
    return "\n".join(lines) + "\n"
