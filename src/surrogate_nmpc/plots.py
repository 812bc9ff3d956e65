"""Figures of single closed-loop runs (`surrogate-nmpc plot RUN_DIR [RUN_DIR ...]`, `run --plot`).

Three PNGs, several runs overlaid in each: the controlled outputs with their setpoints, the
manipulated inputs with their bounds, and the solve time per step. Drawn with the bench report's
series styles, so a run looks the same here as in a bench's figures.
"""

from __future__ import annotations

from pathlib import Path

from .errors import ConfigError, ExistingOutputError, RecordError
from .paths import check_writable_dir, check_writable_file
from .results import SUMMARY_FILE, combination_label, read_json, read_steps, run_folder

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

    from .bench.report import (
        draw_bounds,
        draw_setpoint,
        legend,
        mark_changes,
        save_figure,
        series_style,
        setpoint_changes,
    )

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
