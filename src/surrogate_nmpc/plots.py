"""Every figure the library draws, in one style (matplotlib, imported only to draw).

- Single closed-loop runs (`plot_runs`: `surrogate-nmpc plot RUN_DIR [RUN_DIR ...]`, `run --plot`):
  three PNGs, several runs overlaid in each: the controlled outputs with their setpoints, the
  manipulated inputs with their bounds, and the solve time per step.
- A bench's figures (`write_figures`: the paper's Figs 9-12 per plant; `write_scaling_figures`: solve
  time against a swept option), from the records `bench.report` loads (`BenchRecords`).

A run looks the same in both: one series style (`series_style`), setpoints, bounds and setpoint
changes drawn by the same helpers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .bench.scaling import curves, fitted_slope, measured, scaling_rows, slope_cell, stopped_early
from .errors import ConfigError, ExistingOutputError, RecordError
from .paths import check_writable_dir, check_writable_file
from .records.analysis import run_folder
from .records.json_files import read_json
from .records.run_folder import combination_label
from .records.steps import read_steps
from .records.summary import SUMMARY_FILE
from .safe_writes import write_figure
from .status import RunEnd, run_end

PLOT_FILES = ("outputs.png", "inputs.png", "solve_time.png")


class _Run:
    def __init__(self, folder: Path):
        self.folder = run_folder(folder)
        self.summary = read_json(folder / SUMMARY_FILE) or {}
        self.steps = read_steps(folder)
        if not self.steps:
            raise RecordError(f"{folder} holds no recorded steps to plot")
        self.plant = self.summary.get("plant") or {}
        self.label = combination_label(self.summary.get("config") or {}) or folder.name

    @property
    def t(self) -> list[float]:
        return [s["t"] for s in self.steps]


def plot_runs(run_dirs, out_dir: str | Path | None = None, overwrite: bool = False) -> list[Path]:
    """Write outputs.png, inputs.png and solve_time.png of the runs in `run_dirs` into `out_dir`
    (default: the run's own folder; required for several runs), replacing those already there only
    with `overwrite`. Needs matplotlib."""
    try:
        import matplotlib
    except ImportError:
        raise ConfigError("plots need matplotlib: pip install 'surrogate-nmpc[bench]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [_Run(Path(d)) for d in run_dirs]
    if not runs:
        raise ConfigError("plot needs at least one run folder")
    if out_dir is None:
        if len(runs) > 1:
            raise ConfigError("plotting several runs needs --out DIR for the figures")
        out_dir, flag = runs[0].folder, "plot into the run's folder"
    else:
        out_dir, flag = Path(out_dir), "--out"
    check_writable_dir(out_dir, flag)
    for name in PLOT_FILES:  # a figure that cannot be written is refused before any is drawn
        check_writable_file(out_dir / name, flag)
    held = [name for name in PLOT_FILES if (out_dir / name).exists()]
    if held and not overwrite:
        raise ExistingOutputError(f"{out_dir} already holds figures ({', '.join(held)})")
    out_dir.mkdir(parents=True, exist_ok=True)
    if len({r.label for r in runs}) < len(runs):  # same combination twice: name them by folder
        for r in runs:
            r.label = f"{r.label} ({r.folder})"
    ref = max(runs, key=lambda r: len(r.steps))
    units = ref.plant.get("units", {})
    t_unit = units.get("t", "time")
    changes = setpoint_changes(ref.steps)
    outputs = ref.plant.get("outputs") or [f"y{j}" for j in range(len(ref.steps[0]["y"]))]
    inputs = ref.plant.get("inputs") or [f"u{j}" for j in range(len(ref.steps[0]["u"]))]
    monitored = set(ref.plant.get("monitored_outputs", []))
    bounds = ref.plant.get("input_bounds") or [[None] * len(inputs)] * 2

    def style(i, run):
        return series_style(i, run.label, "-", len(run.steps))

    def panels(names, title, draw):
        fig, axes = plt.subplots(len(names), 1, figsize=(10, 2.8 * len(names)), sharex=True, squeeze=False)
        for j, name in enumerate(names):
            ax = axes[j, 0]
            draw(ax, j, name)
            mark_changes(ax, changes)
            ax.set_ylabel(f"{name} [{units.get(name, '-')}]")
            ax.grid(True, alpha=0.3)
        axes[0, 0].set_title(title)
        axes[-1, 0].set_xlabel(f"time [{t_unit}]")
        legend(axes[0, 0])
        return fig

    def draw_output(ax, j, name):
        if name not in monitored:
            draw_setpoint(ax, ref.steps, j)
        for i, run in enumerate(runs):
            ax.plot(run.t, [s["y"][j] for s in run.steps], **style(i, run))

    def draw_input(ax, j, name):
        for i, run in enumerate(runs):
            ax.step(run.t, [s["u"][j] for s in run.steps], where="post", **style(i, run))
        draw_bounds(ax, bounds[0][j], bounds[1][j])

    written = [
        save_figure(
            panels(outputs, "controlled outputs and setpoints", draw_output), out_dir / PLOT_FILES[0]
        ),
        save_figure(panels(inputs, "manipulated inputs and bounds", draw_input), out_dir / PLOT_FILES[1]),
    ]
    fig, ax = plt.subplots(figsize=(10, 4))
    for i, run in enumerate(runs):
        ax.semilogy(run.t, [s["solve_time_s"] for s in run.steps], **style(i, run))
    mark_changes(ax, changes)
    ax.set(xlabel=f"time [{t_unit}]", ylabel="solve wall-clock [s]", title="solve time per step")
    ax.grid(True, which="both", alpha=0.3)
    legend(ax)
    written.append(save_figure(fig, out_dir / PLOT_FILES[2]))
    return written


# --- a bench's figures ----------------------------------------------------------------------------

#: distances below this are drawn at it on the log axis of Fig. 11 (identical runs give exactly 0)
DISTANCE_FLOOR = 1e-16


def trajectory_distance(a: np.ndarray, b: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """Paper eqs 35-36 at every step: sum_i ((a_i - b_i) / factor_i)^2 over the variables of a step.

    `a`, `b` are shaped (steps, ...) and compared over their common steps; `factor` broadcasts
    against one step (we use each variable's bound range, so 1 means "a whole range apart")."""
    n = min(len(a), len(b))
    diff = (np.asarray(a[:n], dtype=float) - np.asarray(b[:n], dtype=float)) / np.asarray(factor, dtype=float)
    return np.sum(diff.reshape(n, -1) ** 2, axis=1)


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


def _style(index: int, rec) -> dict:
    """A distinct colour and marker per run and a line style per model; a run that stopped early says so."""
    label = rec.label
    stopped = _stopped_early(rec)
    if stopped:
        label += f" ({stopped} after {len(rec.steps)} steps)"
    return series_style(index, label, _MODEL_STYLES.get(rec.case.model, "-."), len(rec.steps))


def _stopped_early(rec) -> str | None:
    """How a run with fewer steps than asked for ended ('time limit', 'failed', ...), None when it did not."""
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


def _plant_info(group: list) -> dict:
    return next((r.summary["plant"] for r in group if r.summary.get("plant")), {})


def write_figures(records: list, out_dir: Path) -> list[Path]:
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

    def __init__(self, plt, plant: str, group: list, out_dir: Path):
        self.plt, self.plant, self.group, self.out_dir = plt, plant, group, out_dir
        self.info = _plant_info(group)
        self.units = self.info.get("units", {})
        self.t_unit = self.units.get("t", "time")
        self.monitored = set(self.info.get("monitored_outputs", []))
        self.base = next((r for r in group if r.case.baseline), None)
        self.direct = [r for r in group if r.case.approach != "shooting"]
        self.shooting = [r for r in group if r.case.approach == "shooting"]
        self.changes = setpoint_changes(max(group, key=lambda r: len(r.steps)).steps)

    def _mark_changes(self, ax) -> None:
        mark_changes(ax, self.changes)

    def _series(self, ax, i: int, rec, t: list[float], y, plot=None) -> None:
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


def write_scaling_figures(records: list, out_dir: Path) -> list[Path]:
    """scaling_<plant>_<option>.png for each plant and swept parameter (see `scaling`): log-log average
    solve time against the value, one line per combination through its measured cases, a cross on
    those stopped early."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {rec.case.sweep.combination: rec.label for rec in records if rec.case.sweep}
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
