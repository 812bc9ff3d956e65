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

from ..results import SUMMARY_FILE, StepRecord, read_json, read_steps, summarize
from ..status import CaseState
from .matrix import BenchCase
from .runner import CASES_FILE, OUTCOME_FILE

TABLE_COLUMNS = (
    ("benchmark", "benchmark"),
    ("approach", "solution approach"),
    ("model", "model"),
    ("variant", "variant"),
    ("backend", "backend"),
    ("transcriber", "transcriber"),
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
            "benchmark": self.case.plant,
            "approach": self.case.approach,
            "model": self.case.model,
            "variant": self.case.variant,
            "backend": backend or "",
            "transcriber": self.case.transcriber,
            "avg_s": stats["solve_time_avg_s"],
            "first_s": stats["solve_time_first_s"],
            "variables": summary.get("n_variables"),
            "iterations": stats["iterations_avg"],
            "failed": stats["n_failed"],
            "steps": stats["n_steps"],
            "build_s": summary.get("build_time_s", math.nan),
            "peak_rss_mb": summary.get("peak_rss_mb", math.nan),
            "paper_avg_s": paper.avg_s if paper else None,
            "paper_first_s": paper.first_s if paper else None,
            "paper_variables": paper.variables if paper else None,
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
    return [BenchRecords(out_dir, case) for case in cases]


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


def _cell(key: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if key in ("avg_s", "first_s", "paper_avg_s", "paper_first_s"):
        return f"{value:.4g}"
    if key in ("build_s", "iterations"):
        return f"{value:.1f}" if key == "iterations" else f"{value:.2f}"
    if key == "peak_rss_mb":
        return f"{value:.0f}"
    if key == "vs_baseline":
        return f"{value:.2f}x"
    return str(value)


def markdown_table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(title for _, title in TABLE_COLUMNS) + " |", "|" + "---|" * len(TABLE_COLUMNS)]
    for row in rows:
        cells = [_cell(key, row[key]) for key, _ in TABLE_COLUMNS]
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
                }
            )
    return ratios


def markdown_ratios(ratios: list[dict]) -> str:
    lines = [
        "| benchmark | approach | model | backend | variant | against | avg ratio | first-solve ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in ratios:
        lines.append(
            f"| {r['benchmark']} | {r['approach']} | {r['model']} | {r['backend']} | {r['variant']} | "
            f"{r['reference'] or '-'} | {_cell('vs_baseline', r['avg_ratio'])} | {_cell('vs_baseline', r['first_ratio'])} |"
        )
    return "\n".join(lines) + "\n"


def csv_table(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow([key for key, _ in TABLE_COLUMNS] + ["message"])
    for row in rows:
        writer.writerow([_cell(key, row[key]) for key, _ in TABLE_COLUMNS] + [row["message"]])
    return buffer.getvalue()


def trajectory_distance(a: np.ndarray, b: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """Paper eqs 35-36 at every step: sum_i ((a_i - b_i) / factor_i)^2 over the variables of a step.

    `a`, `b` are shaped (steps, ...) and compared over their common steps; `factor` broadcasts
    against one step (we use each variable's bound range, so 1 means "a whole range apart")."""
    n = min(len(a), len(b))
    diff = (np.asarray(a[:n], dtype=float) - np.asarray(b[:n], dtype=float)) / np.asarray(factor, dtype=float)
    return np.sum(diff.reshape(n, -1) ** 2, axis=1)


def _label(rec: BenchRecords) -> str:
    """'mechanistic / direct transcription / pyomo-cyipopt / direct-dae': the transcriber always
    (direct and direct-dae runs are otherwise alike), unless the approach already names it."""
    parts = [rec.case.model, rec.case.approach]
    if rec.case.variant:
        parts.append(rec.case.variant)
    if rec.case.backend:
        parts.append(rec.case.backend)
    if rec.case.transcriber != rec.case.approach:
        parts.append(rec.case.transcriber)
    return " / ".join(parts)


#: line style per model, so that runs of the same model read as one family
_MODEL_STYLES = {"mechanistic": "-", "PINN": "--", "PICNN": ":"}


def _style(index: int, rec: BenchRecords) -> dict:
    """A distinct colour per run (20 of them) and a line style per model."""
    import matplotlib.pyplot as plt

    return {
        "color": plt.cm.tab20(index % 20),
        "linestyle": _MODEL_STYLES.get(rec.case.model, "-."),
        "label": _label(rec),
        "linewidth": 1.4,
    }


def _legend(ax) -> None:
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _setpoint_changes(steps: list[dict]) -> list[float]:
    return [s["t"] for prev, s in zip(steps, steps[1:]) if s["setpoint"] != prev["setpoint"]]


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
        self.changes = _setpoint_changes(max(group, key=lambda r: len(r.steps)).steps)

    def _mark_changes(self, ax) -> None:
        for i, t in enumerate(self.changes):
            ax.axvline(
                t, color="red", linestyle="--", linewidth=1, label="setpoint change" if i == 0 else None
            )

    def solve_time(self) -> list[Path]:
        """Fig. 9: solve time per step."""
        fig, ax = self.plt.subplots(figsize=(12, 5))
        for i, rec in enumerate(self.direct):
            ax.semilogy([s["t"] for s in rec.steps], rec.solve_times, **_style(i, rec))
        self._mark_changes(ax)
        ax.set(
            xlabel=f"time [{self.t_unit}]",
            ylabel="NMPC solve wall-clock [s]",
            title=f"{self.plant}: solve time per step",
        )
        _legend(ax)
        ax.grid(True, which="both", alpha=0.3)
        return [_save(fig, self.out_dir / f"fig9_solve_time_{self.plant}.png")]

    def tracking(self) -> list[Path]:
        """Fig. 10 and 12: tracking of the controlled outputs (direct transcription, single shooting)."""
        outputs, written = self.info.get("outputs", []), []
        for name, runs in (("fig10_tracking", self.direct), ("fig12_shooting_tracking", self.shooting)):
            if not runs or not outputs:
                continue
            runs = runs if self.base in runs or self.base is None else [self.base, *runs]
            fig, axes = self.plt.subplots(
                len(outputs), 1, figsize=(12, 3.2 * len(outputs)), sharex=True, squeeze=False
            )
            for j, output in enumerate(outputs):
                ax = axes[j, 0]
                ref = max(runs, key=lambda r: len(r.steps))
                monitored = output in self.monitored
                if (
                    not monitored
                ):  # a monitored output's setpoint is never aimed at: drawing it reads as failed tracking
                    ax.step(
                        [s["t"] for s in ref.steps],
                        [s["setpoint"][j] for s in ref.steps],
                        where="post",
                        color="black",
                        linestyle=":",
                        label="setpoint",
                    )
                for i, rec in enumerate(runs):
                    ax.plot([s["t"] for s in rec.steps], [s["y"][j] for s in rec.steps], **_style(i, rec))
                unit = self.units.get(output, "-")
                ax.set_ylabel(f"{output} [{unit}]" + (" (monitored)" if monitored else ""))
                if monitored:
                    ax.plot([], [], " ", label=f"{output} monitored only (weight 0): no setpoint, no ISE")
                    _legend(ax)
                ax.grid(True, alpha=0.3)
            axes[0, 0].set_title(
                f"{self.plant}: setpoint tracking" + (" (single shooting)" if "shooting" in name else "")
            )
            axes[-1, 0].set_xlabel(f"time [{self.t_unit}]")
            _legend(axes[0, 0])
            written.append(_save(fig, self.out_dir / f"{name}_{self.plant}.png"))
        return written

    def distance(self) -> list[Path]:
        """Fig. 11: distance of state and input trajectories to the mechanistic run."""
        base, info = self.base, self.info
        others = [r for r in self.group if r is not base]
        if base is None or not info.get("state_bounds") or not others:
            return []
        x_lo, x_hi = (np.asarray(b) for b in info["state_bounds"])
        u_lo, u_hi = (np.asarray(b) for b in info["input_bounds"])
        x_factor = np.where(x_hi > x_lo, x_hi - x_lo, 1.0)
        u_factor = np.where(u_hi > u_lo, u_hi - u_lo, 1.0)
        fig, axes = self.plt.subplots(2, 1, figsize=(12, 7), sharex=True)
        base_x = np.array([s["x"] for s in base.steps])
        base_u = np.array([s["u"] for s in base.steps])
        for i, rec in enumerate(others):
            t = [s["t"] for s in rec.steps][: len(base.steps)]
            dx = trajectory_distance(base_x, np.array([s["x"] for s in rec.steps]), x_factor)
            du = trajectory_distance(base_u, np.array([s["u"] for s in rec.steps]), u_factor)
            axes[0].semilogy(t, np.maximum(dx, DISTANCE_FLOOR), **_style(i, rec))
            axes[1].semilogy(t, np.maximum(du, DISTANCE_FLOOR), **_style(i, rec))
        axes[0].set(
            ylabel="state distance (eq. 35) [-]",
            title=f"{self.plant}: distance to {_label(base)} (values below {DISTANCE_FLOOR:g} drawn at it)",
        )
        axes[1].set(ylabel="input distance (eq. 36) [-]", xlabel=f"time [{self.t_unit}]")
        for ax in axes:
            ax.grid(True, which="both", alpha=0.3)
        _legend(axes[0])
        return [_save(fig, self.out_dir / f"fig11_trajectory_distance_{self.plant}.png")]


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def write_report(out_dir: str | Path, figures: bool = True) -> dict[str, list[Path]]:
    """Write table3.md, table3.csv and the figures into `out_dir` from the records there."""
    out_dir = Path(out_dir)
    records = load_records(out_dir)
    rows = table_rows(records)
    text = markdown_table(rows)
    ratios = variant_ratios(rows)
    if ratios:
        text += (
            "\nSame approach, model and backend, measured in this run (ratio = this variant / the other):\n\n"
        )
        text += markdown_ratios(ratios)
    (out_dir / "table3.md").write_text(text, encoding="utf-8")
    (out_dir / "table3.csv").write_text(csv_table(rows), encoding="utf-8")
    written = {"tables": [out_dir / "table3.md", out_dir / "table3.csv"], "figures": []}
    if figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            written["missing"] = ["figures need matplotlib: pip install 'surrogate-nmpc[bench]'"]
        else:
            written["figures"] = write_figures(records, out_dir)
    return written
