"""Tables and figures of a bench, rebuilt from its records alone (`surrogate-nmpc report DIR`).

Timing columns are recomputed from each combination's `steps.jsonl`, so a combination stopped by
its time limit or killed mid-run still reports the steps it completed. Figures follow the
reference study: solve time per step (its Fig. 9), setpoint tracking (Fig. 10), trajectory distance
to the mechanistic run (Fig. 11, eqs 35-36) and shooting tracking (Fig. 12).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ..errors import ExistingOutputError
from ..results import SUMMARY_FILE, StepRecord, pandas_or_say_so, read_json, read_steps, summarize
from ..safe_writes import write_figure, write_text
from ..status import CaseState
from .matrix import BenchCase
from .runner import CASES_FILE, OUTCOME_FILE
from .scaling import (
    SCALING_COLUMNS,
    curves,
    fitted_slope,
    markdown_shared,
    markdown_slopes,
    measured,
    scaling_rows,
    slope_cell,
    stopped_early,
)

TABLE_COLUMNS = (
    ("id", "id"),
    ("benchmark", "benchmark"),
    ("approach", "solution approach"),
    ("model", "model"),
    ("variant", "variant"),
    ("backend", "backend"),
    ("transcriber", "transcriber"),
    ("linear_solver", "linear solver"),
    ("avg_s", "avg s/solve"),
    ("first_s", "first solve s"),
    ("variables", "variables"),
    ("iterations", "iterations/solve"),
    ("failed", "failed solves"),
    ("steps", "steps"),
    ("build_s", "build s"),
    ("peak_rss_mb", "peak MB"),
    ("paper_avg_s", "paper avg s"),
    ("paper_first_s", "paper first s"),
    ("paper_variables", "paper variables"),
    ("avg_vs_paper", "avg ours / paper"),
    ("first_vs_paper", "first ours / paper"),
    ("vs_baseline", "avg / mechanistic"),
    ("state", "state"),
)


#: distances below this are drawn at it on the log axis of Fig. 11 (identical runs give exactly 0)
DISTANCE_FLOOR = 1e-16


class BenchRecords:
    """One combination's case, outcome, summary and steps, as found on disk."""

    def __init__(self, out_dir: Path, case: dict):
        self.case = BenchCase.model_validate(case)
        folder = out_dir / self.case.id
        self.outcome = read_json(folder / OUTCOME_FILE) or {"state": CaseState.NOT_RUN, "message": ""}
        self.summary = read_json(folder / SUMMARY_FILE) or {}
        self.steps = read_steps(folder)
        self.label = case_label(self.case)

    @property
    def solve_times(self) -> list[float]:
        return [s["solve_time_s"] for s in self.steps]

    def row(self) -> dict:
        summary, paper = self.summary, self.case.paper
        stats = summarize(
            [StepRecord(**step) for step in self.steps], (), 1.0
        )  # the run's own figures, from its steps
        backend = self.case.backend or ((summary.get("config") or {}).get("backend") or {}).get("name")
        return {
            "id": self.case.id,
            "benchmark": self.case.plant,
            "approach": self.case.approach,
            "model": self.case.model,
            "variant": self.case.variant,
            "backend": backend or "",
            "transcriber": self.case.transcriber,
            "linear_solver": (summary.get("solver") or {}).get("linear_solver"),
            "avg_s": stats["solve_time_avg_s"],
            "first_s": stats["solve_time_first_s"],
            "median_s": stats["solve_time_median_s"],
            "variables": summary.get("n_variables"),
            "iterations": stats["iterations_avg"],
            "failed": stats["n_failed"],
            "steps": stats["n_steps"],
            "build_s": summary.get("build_time_s", math.nan),
            "peak_rss_mb": summary.get("peak_rss_mb", math.nan),
            "paper_avg_s": paper.avg_s if paper else None,
            "paper_first_s": paper.first_s if paper else None,
            "paper_variables": paper.variables if paper else None,
            # our time over the paper's (its machine, its software): how far the reproduction is from it
            "avg_vs_paper": _ratio(stats["solve_time_avg_s"], paper.avg_s) if paper else None,
            "first_vs_paper": _ratio(stats["solve_time_first_s"], paper.first_s) if paper else None,
            "vs_baseline": None,
            "state": self.outcome["state"],
            "message": self.outcome.get("message", ""),
        }


def load_records(out_dir: str | Path) -> list[BenchRecords]:
    out_dir = Path(out_dir)
    cases = read_json(out_dir / CASES_FILE)
    if cases is None:
        from ..errors import ConfigError

        raise ConfigError(
            f"{out_dir} holds no bench records ({CASES_FILE} is missing): run `surrogate-nmpc bench` into it first"
        )
    records = [BenchRecords(out_dir, case) for case in cases]
    labels = [rec.label for rec in records]
    for rec in records:  # runs alike but for a model file or an option: told apart by their ids
        if labels.count(rec.label) > 1:
            rec.label = f"{rec.label} [{rec.case.id}]"
    return records


def load_bench(out_dir: str | Path):
    """A bench's table (the rows of table3.csv, one per combination, with `id`) as a pandas DataFrame,
    rebuilt from the records in `out_dir`. Needs pandas."""
    pd = pandas_or_say_so()
    return pd.DataFrame(table_rows(load_records(out_dir)))


def table_rows(records: list[BenchRecords]) -> list[dict]:
    """One row per combination; `vs_baseline` is its average solve over its plant's baseline average."""
    rows = [r.row() for r in records]
    for rec, row in zip(records, rows):
        base = next(
            (
                other_row
                for other, other_row in zip(records, rows)
                if other.case.baseline and other.case.plant == rec.case.plant
            ),
            None,
        )
        if base:
            row["vs_baseline"] = _ratio(row["avg_s"], base["avg_s"])
    return rows


def _ratio(value: float, reference: float) -> float:
    """value / reference, NaN (an empty cell) where the reference is missing or zero."""
    return value / reference if reference and not math.isnan(reference) else math.nan


def format_cell(key: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if key in ("avg_s", "first_s", "paper_avg_s", "paper_first_s"):
        return f"{value:.4g}"
    if key in ("build_s", "iterations"):
        return f"{value:.1f}" if key == "iterations" else f"{value:.2f}"
    if key == "peak_rss_mb":
        return f"{value:.0f}"
    if key in ("vs_baseline", "avg_vs_paper", "first_vs_paper"):
        return f"{value:.2f}x"
    return str(value)


def markdown_table(rows: list[dict], columns=TABLE_COLUMNS) -> str:
    """`columns` ((key, title), ..., ("state", ...)) of each row; a case that did not complete says why in its last cell."""
    lines = ["| " + " | ".join(title for _, title in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [format_cell(key, row[key]) for key, _ in columns]
        if CaseState(row["state"]) is not CaseState.COMPLETED and row["message"]:
            cells[-1] = f"{row['state']}: {row['message']}".replace("|", "/")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def variant_ratios(rows: list[dict]) -> list[dict]:
    """Rows of the same benchmark, approach, model and backend compared with the first of them
    (structured vs dense EFE, initialized vs cold ECE, exact vs finite-difference shooting, direct vs
    direct-dae). A row's transcriber is named beside its variant where the two rows' differ."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["benchmark"], row["approach"], row["model"], row["backend"]), []).append(row)
    ratios = []
    for (plant, approach, model, backend), group in groups.items():
        reference = group[0]
        for other in group[1:]:
            variant, against = other["variant"], reference["variant"]
            if other.get("transcriber") != reference.get("transcriber"):
                variant, against = (
                    " ".join(filter(None, [r["variant"], f"({r.get('transcriber')})"]))
                    for r in (other, reference)
                )
            elif variant == against:  # alike but for a model file or an option: their ids say which
                variant, against = other["id"], reference["id"]
            ratios.append(
                {
                    "benchmark": plant,
                    "approach": approach,
                    "model": model,
                    "backend": backend,
                    "variant": variant,
                    "reference": against,
                    "avg_ratio": _ratio(other["avg_s"], reference["avg_s"]),
                    "first_ratio": _ratio(other["first_s"], reference["first_s"]),
                    "median_ratio": _ratio(other.get("median_s"), reference.get("median_s")),
                }
            )
    return ratios


def backend_ratios(rows: list[dict]) -> list[dict]:
    """Rows of the same benchmark, approach, model, variant and transcriber on different backends, each
    compared with every earlier one (pyomo-casadi against pyomo-cyipopt: the same compiled model, another
    Ipopt)."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (row["benchmark"], row["approach"], row["model"], row["variant"], row.get("transcriber"))
        groups.setdefault(key, []).append(row)
    ratios = []
    for group in groups.values():
        for i, other in enumerate(group):
            for reference in group[:i]:
                if other["backend"] != reference["backend"]:
                    ratios.append(_backend_ratio(other, reference))
    return ratios


def _backend_ratio(other: dict, reference: dict) -> dict:
    return {
        "benchmark": other["benchmark"],
        "approach": other["approach"],
        "model": other["model"],
        "backend": other["backend"],
        "variant": other["variant"] or "",
        "reference": reference["backend"],
        "avg_ratio": _ratio(other["avg_s"], reference["avg_s"]),
        "first_ratio": _ratio(other["first_s"], reference["first_s"]),
        "median_ratio": _ratio(other.get("median_s"), reference.get("median_s")),
    }


def markdown_ratios(ratios: list[dict]) -> str:
    lines = [
        "| benchmark | approach | model | backend | variant | against | avg ratio | first-solve ratio | median ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in ratios:
        cells = [format_cell("vs_baseline", r[key]) for key in ("avg_ratio", "first_ratio")]
        cells.append(format_cell("vs_baseline", r.get("median_ratio")))
        lines.append(
            f"| {r['benchmark']} | {r['approach']} | {r['model']} | {r['backend']} | {r['variant']} | "
            f"{r['reference'] or '-'} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines) + "\n"


def csv_table(rows: list[dict], columns=TABLE_COLUMNS) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow([key for key, _ in columns] + ["message"])
    for row in rows:
        writer.writerow([format_cell(key, row[key]) for key, _ in columns] + [row["message"]])
    return buffer.getvalue()


def trajectory_distance(a: np.ndarray, b: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """Paper eqs 35-36 at every step: sum_i ((a_i - b_i) / factor_i)^2 over the variables of a step.

    `a`, `b` are shaped (steps, ...) and compared over their common steps; `factor` broadcasts
    against one step (we use each variable's bound range, so 1 means "a whole range apart")."""
    n = min(len(a), len(b))
    diff = (np.asarray(a[:n], dtype=float) - np.asarray(b[:n], dtype=float)) / np.asarray(factor, dtype=float)
    return np.sum(diff.reshape(n, -1) ** 2, axis=1)


def case_label(case) -> str:
    """'mechanistic / direct transcription / pyomo-cyipopt / direct-dae': the transcriber always
    (direct and direct-dae runs are otherwise alike), unless the approach already names it."""
    parts = [case.model, case.approach]
    if case.variant:
        parts.append(case.variant)
    if case.backend:
        parts.append(case.backend)
    if case.transcriber != case.approach:
        parts.append(case.transcriber)
    return " / ".join(parts)


#: line style per model, so that runs of the same model read as one family
_MODEL_STYLES = {"mechanistic": "-", "PINN": "--", "PICNN": ":"}

#: series colours: tab10 without its grey (grey and black are the setpoint's and its changes')
SERIES_COLORS = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#bcbd22",
    "#17becf",
)
#: one marker per series too, so that runs sharing a colour (from the tenth on) still differ
SERIES_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">", "h")
#: the setpoint-change line: black, dash-dot-dot; no series is drawn in black or in this pattern
SETPOINT_CHANGE_STYLE = {
    "color": "black",
    "linestyle": (0, (6, 2, 1, 2, 1, 2)),
    "linewidth": 1.0,
    "alpha": 0.7,
}


def series_style(index: int, label: str | None, linestyle: str = "-", n_points: int = 0) -> dict:
    """Matplotlib keywords of the `index`-th series of a figure: colours and markers that stay apart for
    ~20 series (colour i mod 9, marker i mod 11), a few markers along the line (not one per point)."""
    return {
        "color": SERIES_COLORS[index % len(SERIES_COLORS)],
        "marker": SERIES_MARKERS[index % len(SERIES_MARKERS)],
        "markevery": max(1, n_points // 8) if n_points else None,
        "markersize": 4,
        "linestyle": linestyle,
        "label": label,
        "linewidth": 1.4,
    }


def _style(index: int, rec: BenchRecords) -> dict:
    """A distinct colour and marker per run and a line style per model; a run that stopped early says so."""
    label = rec.label
    stopped = _stopped_early(rec)
    if stopped:
        label += f" ({stopped} after {len(rec.steps)} steps)"
    return series_style(index, label, _MODEL_STYLES.get(rec.case.model, "-."), len(rec.steps))


def _stopped_early(rec) -> str | None:
    """How a run with fewer steps than asked for ended ('time limit', 'failed', ...), None when it did not."""
    from ..status import RunEnd, run_end

    end, _ = run_end(rec.summary)
    wanted = (rec.summary.get("config") or {}).get("steps")
    if end is None or end is RunEnd.COMPLETED:
        return None
    if isinstance(wanted, int) and len(rec.steps) >= wanted:
        return None
    return end.value


def mark_stop(ax, t: list[float], y: list[float], style: dict) -> None:
    """A cross at the last point of a run that stopped early."""
    if t:
        ax.plot(t[-1], y[-1], marker="x", markersize=9, markeredgewidth=2, color=style["color"], linestyle="")


def legend(ax) -> None:
    """The legend outside the axes, on the right."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def setpoint_changes(steps: list[dict]) -> list[float]:
    """Times at which the setpoint of a run's steps changes."""
    return [s["t"] for prev, s in zip(steps, steps[1:]) if s["setpoint"] != prev["setpoint"]]


def mark_changes(ax, changes: list[float]) -> None:
    """A vertical line at each setpoint change (one legend entry)."""
    for i, t in enumerate(changes):
        ax.axvline(t, **SETPOINT_CHANGE_STYLE, label="setpoint change" if i == 0 else None)


def draw_setpoint(ax, steps: list[dict], j: int) -> None:
    """Output `j`'s setpoint over a run's steps, a black dotted step line."""
    ax.step(
        [s["t"] for s in steps],
        [s["setpoint"][j] for s in steps],
        where="post",
        color="black",
        linestyle=":",
        label="setpoint",
    )


def draw_bounds(ax, lo: float, hi: float) -> None:
    """An input's bounds as grey horizontal lines (infinite ones left out)."""
    finite = [v for v in (lo, hi) if v is not None and math.isfinite(v)]
    for i, value in enumerate(finite):
        ax.axhline(value, color="0.5", linewidth=1.0, linestyle="-", label="bounds" if i == 0 else None)


def _plant_info(group: list[BenchRecords]) -> dict:
    return next((r.summary["plant"] for r in group if r.summary.get("plant")), {})


def write_figures(records: list[BenchRecords], out_dir: Path) -> list[Path]:
    """Figures 9-12 for every plant in the bench; skipped (with a note) when matplotlib is missing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for plant in dict.fromkeys(r.case.plant for r in records):
        group = [r for r in records if r.case.plant == plant and r.steps]
        if group:
            figures = _PlantFigures(plt, plant, group, out_dir)
            written += [*figures.solve_time(), *figures.tracking(), *figures.distance()]
    return written


class _PlantFigures:
    """The figures of one plant's runs, each drawn by a method of its own."""

    def __init__(self, plt, plant: str, group: list[BenchRecords], out_dir: Path):
        self.plt, self.plant, self.group, self.out_dir = plt, plant, group, out_dir
        self.info = _plant_info(group)
        self.units = self.info.get("units", {})
        self.t_unit = self.units.get("t", "time")
        self.monitored = set(self.info.get("monitored_outputs", []))  # absent from older records
        self.base = next((r for r in group if r.case.baseline), None)
        self.direct = [r for r in group if r.case.approach != "shooting"]
        self.shooting = [r for r in group if r.case.approach == "shooting"]
        self.changes = setpoint_changes(max(group, key=lambda r: len(r.steps)).steps)

    def _mark_changes(self, ax) -> None:
        mark_changes(ax, self.changes)

    def _series(self, ax, i: int, rec: BenchRecords, t: list[float], y, plot=None) -> None:
        """One run's series, with a cross where it stopped early; its colour and marker are those of
        its place among the plant's runs, so a run looks the same in every figure."""
        style = _style(self.group.index(rec) if rec in self.group else i, rec)
        (plot or ax.plot)(t, y, **style)
        if _stopped_early(rec):
            mark_stop(ax, list(t), list(y), style)

    def solve_time(self) -> list[Path]:
        """Fig. 9: solve time per step."""
        fig, ax = self.plt.subplots(figsize=(12, 5))
        for i, rec in enumerate(self.direct):
            self._series(ax, i, rec, [s["t"] for s in rec.steps], rec.solve_times, ax.semilogy)
        self._mark_changes(ax)
        ax.set(
            xlabel=f"time [{self.t_unit}]",
            ylabel="NMPC solve wall-clock [s]",
            title=f"{self.plant}: solve time per step (x: stopped early)",
        )
        legend(ax)
        ax.grid(True, which="both", alpha=0.3)
        return [save_figure(fig, self.out_dir / f"fig9_solve_time_{self.plant}.png")]

    def tracking(self) -> list[Path]:
        """Fig. 10 and 12: tracking of the controlled outputs (direct transcription, single shooting),
        each output's difference to the mechanistic run (where the runs overlap), and the inputs."""
        outputs, written = self.info.get("outputs", []), []
        inputs = self.info.get("inputs", [])
        bounds = self.info.get("input_bounds") or [[None] * len(inputs)] * 2
        for name, runs in (("fig10_tracking", self.direct), ("fig12_shooting_tracking", self.shooting)):
            if not runs or not outputs:
                continue
            runs = runs if self.base in runs or self.base is None else [self.base, *runs]
            compared = [r for r in runs if r is not self.base] if self.base is not None else []
            n_error = len(outputs) if compared else 0
            n_rows = len(outputs) + n_error + len(inputs)
            fig, axes = self.plt.subplots(n_rows, 1, figsize=(12, 2.8 * n_rows), sharex=True, squeeze=False)
            ref = max(runs, key=lambda r: len(r.steps))
            for j, output in enumerate(outputs):
                ax = axes[j, 0]
                monitored = output in self.monitored
                if (
                    not monitored
                ):  # a monitored output's setpoint is never aimed at: drawing it reads as failed tracking
                    draw_setpoint(ax, ref.steps, j)
                for i, rec in enumerate(runs):
                    self._series(ax, i, rec, [s["t"] for s in rec.steps], [s["y"][j] for s in rec.steps])
                self._mark_changes(ax)
                unit = self.units.get(output, "-")
                ax.set_ylabel(f"{output} [{unit}]" + (" (monitored)" if monitored else ""))
                if monitored:
                    ax.plot([], [], " ", label=f"{output} monitored only (weight 0): no setpoint, no ISE")
                    legend(ax)
                ax.grid(True, alpha=0.3)
            for j, output in enumerate(outputs[:n_error]):
                ax = axes[len(outputs) + j, 0]
                base_y = np.array([s["y"][j] for s in self.base.steps])
                for i, rec in enumerate(runs):
                    if rec is self.base:
                        continue
                    n = min(len(rec.steps), len(base_y))
                    error = np.array([s["y"][j] for s in rec.steps[:n]]) - base_y[:n]
                    self._series(ax, i, rec, [s["t"] for s in rec.steps[:n]], error)
                ax.axhline(0.0, color="0.5", linewidth=0.8)
                self._mark_changes(ax)
                ax.set_ylabel(f"{output} - mechanistic [{self.units.get(output, '-')}]", fontsize=8)
                ax.grid(True, alpha=0.3)
            for j, name_u in enumerate(inputs):
                ax = axes[len(outputs) + n_error + j, 0]
                for i, rec in enumerate(runs):
                    self._series(ax, i, rec, [s["t"] for s in rec.steps], [s["u"][j] for s in rec.steps])
                draw_bounds(ax, bounds[0][j], bounds[1][j])
                self._mark_changes(ax)
                ax.set_ylabel(f"{name_u} [{self.units.get(name_u, '-')}]")
                ax.grid(True, alpha=0.3)
            axes[0, 0].set_title(
                f"{self.plant}: setpoint tracking"
                + (" (single shooting)" if "shooting" in name else "")
                + (", output difference to the mechanistic run" if n_error else "")
                + " and inputs (x: stopped early)"
            )
            axes[-1, 0].set_xlabel(f"time [{self.t_unit}]")
            legend(axes[0, 0])
            written.append(save_figure(fig, self.out_dir / f"{name}_{self.plant}.png"))
        return written

    def distance(self) -> list[Path]:
        """Fig. 11: distance of state and input trajectories to the mechanistic run."""
        base, info = self.base, self.info
        # runs on another grid (a sweep of n_nodes) have other states: no distance to the baseline's
        shape = np.shape(base.steps[0]["x"]) if base is not None else None
        others = [r for r in self.group if r is not base and np.shape(r.steps[0]["x"]) == shape]
        if base is None or not info.get("state_bounds") or not others:
            return []
        x_lo, x_hi = (np.asarray(b) for b in info["state_bounds"])
        u_lo, u_hi = (np.asarray(b) for b in info["input_bounds"])
        x_factor = np.where(x_hi > x_lo, x_hi - x_lo, 1.0)
        u_factor = np.where(u_hi > u_lo, u_hi - u_lo, 1.0)
        fig, axes = self.plt.subplots(2, 1, figsize=(12, 7), sharex=True)
        base_x = np.array([s["x"] for s in base.steps])
        base_u = np.array([s["u"] for s in base.steps])
        curves = []
        for rec in others:
            t = [s["t"] for s in rec.steps][: len(base.steps)]
            dx = trajectory_distance(base_x, np.array([s["x"] for s in rec.steps]), x_factor)
            du = trajectory_distance(base_u, np.array([s["u"] for s in rec.steps]), u_factor)
            curves.append((rec, t, dx, du))
        floors = []
        for row in (2, 3):
            values = np.concatenate([c[row] for c in curves]) if curves else np.array([])
            floors.append(distance_floor(values))
        for i, (rec, t, dx, du) in enumerate(curves):
            self._series(axes[0], i, rec, t, np.maximum(dx, floors[0]), axes[0].semilogy)
            self._series(axes[1], i, rec, t, np.maximum(du, floors[1]), axes[1].semilogy)
        for ax, floor in zip(axes, floors):
            ax.set_ylim(bottom=floor / 2)
            self._mark_changes(ax)
        axes[0].set(
            ylabel="state distance (eq. 35) [-]",
            title=f"{self.plant}: distance to {base.label} (values below {floors[0]:.0e} drawn at it)",
        )
        axes[1].set(
            ylabel="input distance (eq. 36) [-]",
            xlabel=f"time [{self.t_unit}]",
            title=f"(values below {floors[1]:.0e} drawn at it)",
        )
        for ax in axes:
            ax.grid(True, which="both", alpha=0.3)
        legend(axes[0])
        return [save_figure(fig, self.out_dir / f"fig11_trajectory_distance_{self.plant}.png")]


#: the log axis of Fig. 11 spans at most this many decades below its largest distance
DISTANCE_DECADES = 6


def distance_floor(values: np.ndarray) -> float:
    """The lowest distance Fig. 11 draws: DISTANCE_DECADES below the largest one, and never below
    DISTANCE_FLOOR (identical runs give exactly 0, numerically equal ones ~1e-30)."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    top = float(values.max()) if values.size else 0.0
    return max(DISTANCE_FLOOR, top * 10.0**-DISTANCE_DECADES)


def save_figure(fig, path: Path) -> Path:
    fig.tight_layout()
    write_figure(fig, path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def write_scaling_figures(records: list[BenchRecords], out_dir: Path) -> list[Path]:
    """scaling_<plant>_<option>.png for each plant and swept parameter (see `scaling`): log-log average
    solve time against the value, one line per combination through its measured cases, a cross on
    those stopped early."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {rec.case.sweep.combination: case_label(rec.case) for rec in records if rec.case.sweep}
    written = []
    for (plant, parameter), group in curves(scaling_rows(records)).items():
        done = {combination: measured(own) for combination, own in group.items()}
        if not any(done.values()):
            continue
        option = parameter.rsplit(".", 1)[-1]
        fig, ax = plt.subplots(figsize=(13, 5))
        for i, (combination, points) in enumerate(done.items()):
            if not points:
                ax.plot([], [], " ", label=f"{labels[combination]}: no case with an average solve time")
                continue
            values, times = [r["value"] for r in points], [r["avg_s"] for r in points]
            slope = slope_cell(fitted_slope(values, times)) or "n/a"
            style = series_style(i, f"{labels[combination]} (slope {slope})")
            ax.loglog(values, times, **style)
            for row in filter(stopped_early, points):
                mark_stop(ax, [row["value"]], [row["avg_s"]], style)
        ticks = sorted({r["value"] for points in done.values() for r in points})
        ax.set_xticks(ticks, [str(v) for v in ticks])
        ax.tick_params(axis="x", which="minor", bottom=False, labelbottom=False)  # the values are the ticks
        ax.set(
            xlabel=option,
            ylabel="average NMPC solve wall-clock [s]",
            title=f"{plant}: solve time against {option} (x: stopped early)",
        )
        ax.grid(True, which="both", alpha=0.3)
        legend(ax)
        written.append(save_figure(fig, out_dir / f"scaling_{plant}_{option}.png"))
    return written


#: the tables of a report: a folder holding one of them holds a report
REPORT_TABLES = ("table3.md", "table3.csv", "scaling.md", "scaling.csv")


def write_report(out_dir: str | Path, figures: bool = True, overwrite: bool = False) -> dict[str, list[Path]]:
    """Write table3.md, table3.csv and the figures into `out_dir` from the records there, and for a
    bench with sweeps scaling.md, scaling.csv and the scaling figures; a report already there is
    replaced only with `overwrite`."""
    out_dir = Path(out_dir)
    held = [name for name in REPORT_TABLES if (out_dir / name).exists()]
    if held and not overwrite:
        raise ExistingOutputError(f"{out_dir} already holds a report ({', '.join(held)})", out_flag=None)
    records = load_records(out_dir)
    rows = table_rows(records)
    text = markdown_table(rows)
    # a sweep's cases differ in its option alone: scaling.md compares them
    ratios = variant_ratios([row for rec, row in zip(records, rows) if rec.case.sweep is None])
    if ratios:
        text += (
            "\nSame approach, model and backend, measured in this run (ratio = this variant / the other):\n\n"
        )
        text += markdown_ratios(ratios)
    ratios = backend_ratios(rows)
    if ratios:
        text += (
            "\nSame approach, model and variant on another backend, measured in this run "
            "(ratio = this backend / the one it is against):\n\n"
        )
        text += markdown_ratios(ratios)
    write_text(out_dir / "table3.md", text)
    write_text(out_dir / "table3.csv", csv_table(rows))
    written = {"tables": [out_dir / "table3.md", out_dir / "table3.csv"], "figures": []}
    swept = scaling_rows(records)
    if swept:
        scaling_text = (
            markdown_table(swept, SCALING_COLUMNS) + "\n" + markdown_shared(swept) + markdown_slopes(swept)
        )
        write_text(out_dir / "scaling.md", scaling_text)
        write_text(out_dir / "scaling.csv", csv_table(swept, SCALING_COLUMNS))
        written["tables"] += [out_dir / "scaling.md", out_dir / "scaling.csv"]
    if figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            written["missing"] = ["figures need matplotlib: pip install 'surrogate-nmpc[bench]'"]
        else:
            written["figures"] = write_figures(records, out_dir) + write_scaling_figures(records, out_dir)
    return written
