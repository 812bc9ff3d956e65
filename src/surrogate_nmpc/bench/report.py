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

from ..errors import ExistingOutputError
from ..records.analysis import pandas_or_say_so
from ..records.json_files import read_json
from ..records.steps import StepRecord, read_steps
from ..records.summary import SUMMARY_FILE, summarize
from ..safe_writes import write_text
from ..status import CaseState
from .matrix import BenchCase
from .runner import CASES_FILE, OUTCOME_FILE
from .scaling import SCALING_COLUMNS, markdown_shared, markdown_slopes, scaling_rows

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
    ("median_s", "median s/solve"),
    ("vs_baseline_median", "median / mechanistic"),
    ("real_time_factor", "real-time factor"),
    ("state", "state"),
)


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
            [StepRecord.from_json(step) for step in self.steps], (), 1.0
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
            "vs_baseline_median": None,
            # the median solve over the sampling time: above 1, the solve does not fit into a step
            "real_time_factor": _ratio(stats["solve_time_median_s"], _sampling_time(summary)),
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
            row["vs_baseline_median"] = _ratio(row["median_s"], base["median_s"])
    return rows


def _sampling_time(summary: dict) -> float:
    """The plant's sampling time dt from a run's resolved configuration (NaN where it has none)."""
    options = ((summary.get("config") or {}).get("plant") or {}).get("options") or {}
    dt = options.get("dt")
    return float(dt) if isinstance(dt, int | float) else math.nan


def _ratio(value: float, reference: float) -> float:
    """value / reference, NaN (an empty cell) where the reference is missing or zero."""
    return value / reference if reference and not math.isnan(reference) else math.nan


def format_cell(key: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if key in ("avg_s", "first_s", "median_s", "paper_avg_s", "paper_first_s", "real_time_factor"):
        return f"{value:.4g}"
    if key in ("build_s", "iterations"):
        return f"{value:.1f}" if key == "iterations" else f"{value:.2f}"
    if key == "peak_rss_mb":
        return f"{value:.0f}"
    if key in ("vs_baseline", "vs_baseline_median", "avg_vs_paper", "first_vs_paper"):
        return f"{value:.2f}x"
    return str(value)


def table_cells(rows: list[dict], columns=TABLE_COLUMNS) -> tuple[list[str], list[list[str]]]:
    """(titles, cells) of `columns` ((key, title), ..., ("state", ...)) of each row; a case that did not
    complete says why in its last cell. The Markdown and the HTML tables are both made from them."""
    lines = []
    for row in rows:
        cells = [format_cell(key, row[key]) for key, _ in columns]
        if CaseState(row["state"]) is not CaseState.COMPLETED and row["message"]:
            cells[-1] = f"{row['state']}: {row['message']}"
        lines.append(cells)
    return [title for _, title in columns], lines


def markdown_grid(titles: list[str], cells: list[list[str]]) -> str:
    lines = ["| " + " | ".join(titles) + " |", "|" + "---|" * len(titles)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


def markdown_table(rows: list[dict], columns=TABLE_COLUMNS) -> str:
    return markdown_grid(*table_cells(rows, columns))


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


RATIO_TITLES = [
    "benchmark",
    "approach",
    "model",
    "backend",
    "variant",
    "against",
    "avg ratio",
    "first-solve ratio",
    "median ratio",
]


def ratio_cells(ratios: list[dict]) -> tuple[list[str], list[list[str]]]:
    cells = []
    for r in ratios:
        named = [r["benchmark"], r["approach"], r["model"], r["backend"], r["variant"], r["reference"] or "-"]
        measured = [
            format_cell("vs_baseline", r.get(key)) for key in ("avg_ratio", "first_ratio", "median_ratio")
        ]
        cells.append([str(c) for c in named] + measured)
    return RATIO_TITLES, cells


def markdown_ratios(ratios: list[dict]) -> str:
    return markdown_grid(*ratio_cells(ratios))


def csv_table(rows: list[dict], columns=TABLE_COLUMNS) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow([key for key, _ in columns] + ["message"])
    for row in rows:
        writer.writerow([format_cell(key, row[key]) for key, _ in columns] + [row["message"]])
    return buffer.getvalue()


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


#: the tables of a report: a folder holding one of them holds a report
REPORT_TABLES = ("table3.md", "table3.csv", "scaling.md", "scaling.csv", "report.html")


#: the intros of a report's ratio tables, in the Markdown and on the page
VARIANT_RATIOS = "Same approach, model and backend, measured in this run (ratio = this variant / the other):"
BACKEND_RATIOS = (
    "Same approach, model and variant on another backend, measured in this run "
    "(ratio = this backend / the one it is against):"
)


def write_report(
    out_dir: str | Path, figures: bool = True, overwrite: bool = False, html: bool = False
) -> dict[str, list[Path]]:
    """Write table3.md, table3.csv and the figures into `out_dir` from the records there, and for a
    bench with sweeps scaling.md, scaling.csv and the scaling figures; with `html` also report.html,
    one self-contained page of all of it (`html_report`). A report already there is replaced only
    with `overwrite`."""
    out_dir = Path(out_dir)
    held = [name for name in REPORT_TABLES if (out_dir / name).exists()]
    if held and not overwrite:
        raise ExistingOutputError(f"{out_dir} already holds a report ({', '.join(held)})", out_flag=None)
    records = load_records(out_dir)
    rows = table_rows(records)
    sections = [("Combinations", "", *table_cells(rows))]
    # a sweep's cases differ in its option alone: scaling.md compares them
    ratios = variant_ratios([row for rec, row in zip(records, rows) if rec.case.sweep is None])
    if ratios:
        sections.append(("Variants", VARIANT_RATIOS, *ratio_cells(ratios)))
    ratios = backend_ratios(rows)
    if ratios:
        sections.append(("Backends", BACKEND_RATIOS, *ratio_cells(ratios)))
    text = markdown_grid(*sections[0][2:])
    for _, intro, titles, cells in sections[1:]:
        text += f"\n{intro}\n\n" + markdown_grid(titles, cells)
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
        sections.append(("Scaling", "", *table_cells(swept, SCALING_COLUMNS)))
    if figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            written["missing"] = ["figures need matplotlib: pip install 'surrogate-nmpc[bench]'"]
        else:
            from ..plots import write_figures, write_scaling_figures

            written["figures"] = write_figures(records, out_dir) + write_scaling_figures(records, out_dir)
    if html:
        from .html_report import write_html_report

        written["tables"].append(write_html_report(out_dir, records, rows, sections, written["figures"]))
    return written
