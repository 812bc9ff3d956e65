"""Records to analyse (load_run, load_bench, steps.csv), a summary's provenance and `plot`."""

from __future__ import annotations

import csv
import json
import os
import re
import sys

import pytest
from conftest import read_jsonl
from test_cli import run_cli

from surrogate_nmpc.cli import main
from surrogate_nmpc.records.analysis import load_run


@pytest.fixture(scope="module")
def five_steps(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "b1"
    proc = run_cli("run", "b1", "--steps", "5", "--out", str(out), "--quiet", "--plot")
    assert proc.returncode == 0, proc.stderr
    return out


def test_the_summary_records_what_produced_the_run(five_steps):
    summary = json.loads((five_steps / "summary.json").read_text())
    prov = summary["provenance"]
    assert set(prov) >= {"surrogate_nmpc", "python", "packages", "ipopt", "machine", "command"}
    assert prov["packages"]["numpy"] and prov["packages"]["casadi"] == summary["solver"]["casadi_version"]
    assert prov["ipopt"] == summary["solver"]["ipopt_version"]
    assert prov["machine"]["cores"] >= 1 and "cpu" in prov["machine"]
    assert prov["command"][1:] == ["run", "b1", "--steps", "5", "--out", str(five_steps), "--quiet", "--plot"]


def test_provenance_imports_no_module_to_read_a_version():
    from surrogate_nmpc.records.provenance import provenance

    before = set(sys.modules)
    provenance()
    assert not {"torch", "pyomo", "omlt", "onnxruntime"} & (set(sys.modules) - before)


def test_steps_csv_holds_the_steps_as_flat_columns(five_steps):
    steps = read_jsonl(five_steps / "steps.jsonl")
    with (five_steps / "steps.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(steps) == 5
    assert list(rows[0])[:6] == ["k", "t", "y:C_out", "setpoint:C_out", "u:C_in", "u:F"]
    for row, step in zip(rows, steps):
        assert float(row["y:C_out"]) == step["y"][0] and float(row["u:F"]) == step["u"][1]
        assert row["status"] == step["status"] and row["fallback"] == ""


def test_load_run_round_trips_the_records(five_steps):
    pytest.importorskip("pandas")
    steps = read_jsonl(five_steps / "steps.jsonl")
    frame = load_run(five_steps)
    assert list(frame["k"]) == [s["k"] for s in steps]
    assert list(frame["y:C_out"]) == [s["y"][0] for s in steps]
    assert list(frame["u:C_in"]) == [s["u"][0] for s in steps]
    assert list(frame["solve_time_s"]) == [s["solve_time_s"] for s in steps]
    assert list(frame["x"]) == [s["x"] for s in steps]
    assert frame.attrs["summary"]["n_steps"] == 5


def test_load_run_without_pandas_is_one_line(five_steps, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"need pandas: pip install 'surrogate-nmpc\[analysis\]'"):
        load_run(five_steps)


def test_run_plot_and_plot_write_the_figures(five_steps, tmp_path, capsys):
    for name in ("outputs.png", "inputs.png", "solve_time.png"):
        assert (five_steps / name).stat().st_size > 0
    out = tmp_path / "figs"
    assert main(["plot", str(five_steps), str(five_steps), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["inputs.png", "outputs.png", "solve_time.png"]
    assert main(["plot", str(five_steps), str(five_steps)]) == 2
    assert "needs --out" in capsys.readouterr().err


def test_plot_of_a_folder_without_steps_is_one_line(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    assert "holds no recorded steps" in capsys.readouterr().err


def test_load_run_and_plot_of_a_file_instead_of_a_run_folder_are_one_line(five_steps, capsys):
    from surrogate_nmpc.errors import RecordError

    summary = five_steps / "summary.json"
    expected = (
        f"{summary} is a file, not a run folder: give the folder that holds steps.jsonl and summary.json"
    )
    with pytest.raises(
        RecordError, match=f"^{re.escape(expected)} \\(this file's folder, {re.escape(str(five_steps))}\\)$"
    ):
        load_run(summary)
    assert main(["plot", str(summary)]) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="a folder that root cannot write either: /proc")
def test_plot_into_a_read_only_folder_or_onto_a_file_is_one_line(five_steps, tmp_path, capsys):
    blocker = tmp_path / "figures.png"
    blocker.write_text("not a folder")
    (tmp_path / "figs" / "inputs.png").mkdir(parents=True)
    for out, message in (
        ("/proc/figs", "--out /proc/figs: /proc is not writable"),
        (str(blocker), f"--out {blocker}: {blocker} is a file, not a folder"),
        (
            str(tmp_path / "figs"),
            f"--out {tmp_path / 'figs' / 'inputs.png'}: {tmp_path / 'figs' / 'inputs.png'} is a folder",
        ),
    ):
        assert main(["plot", str(five_steps), "--out", out]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert blocker.read_text() == "not a folder" and not (tmp_path / "figs" / "outputs.png").exists()


@pytest.fixture(scope="module")
def small_bench(tmp_path_factory):
    """A baseline run, a copy of it stopped early by its time limit with its input a little off, and a
    combination that never started."""
    from surrogate_nmpc import build
    from surrogate_nmpc.bench.matrix import expand, matrix_from_dict
    from surrogate_nmpc.plugins import load_registry
    from surrogate_nmpc.records.json_files import write_json

    matrix = matrix_from_dict(
        {
            "name": "m",
            "steps": 4,
            "case": [
                {"id": "base", "plant": "b1", "baseline": True},
                {"id": "short", "plant": "b1", "variant": "short"},
                {"id": "never", "plant": "b1", "variant": "never"},
            ],
        },
        "m.toml",
    )
    base, short, never = expand(matrix, load_registry())
    out = tmp_path_factory.mktemp("bench")
    build(base.experiment).run(out / base.id)
    steps = read_jsonl(out / base.id / "steps.jsonl")[:2]
    for s in steps:
        s["u"] = [u + 1e-3 for u in s["u"]]
    (out / short.id).mkdir()
    (out / short.id / "steps.jsonl").write_text("".join(json.dumps(s) + "\n" for s in steps))
    summary = json.loads((out / base.id / "summary.json").read_text())
    write_json(out / short.id / "summary.json", {**summary, "completed": "time limit"})
    write_json(out / "cases.json", [c.model_dump(mode="json") for c in (base, short, never)])
    return out


def test_load_bench_gives_the_table_with_case_ids(small_bench):
    pytest.importorskip("pandas")
    from surrogate_nmpc.bench.report import load_bench

    table = load_bench(small_bench)
    assert list(table["id"]) == ["base", "short", "never"]
    assert list(table["steps"]) == [4, 2, 0]


def test_bench_figures_mark_early_stops_leave_unstarted_runs_out_and_floor_the_distance_axis(
    small_bench, monkeypatch
):
    from surrogate_nmpc import plots
    from surrogate_nmpc.bench import report

    figures = {}

    def keep(fig, path):
        figures[path.name] = fig
        return path

    monkeypatch.setattr(plots, "save_figure", keep)
    report.write_report(small_bench)
    tracking = figures["fig10_tracking_b1.png"]
    # C_out, C_out minus the mechanistic run, then the inputs C_in and F with their bounds
    assert [ax.get_ylabel().split(" [")[0] for ax in tracking.axes] == [
        "C_out",
        "C_out - mechanistic",
        "C_in",
        "F",
    ]
    legend = [t.get_text() for t in tracking.axes[0].get_legend().get_texts()]
    assert any("short" in label and "(time limit after 2 steps)" in label for label in legend), legend
    assert not any("never" in label for label in legend), legend
    assert "bounds" in [line.get_label() for line in tracking.axes[2].lines]
    # the colours of the two runs differ, and no run is drawn like the setpoint change
    styles = [
        (line.get_color(), line.get_marker())
        for line in tracking.axes[0].lines
        if "direct" in line.get_label()
    ]
    assert len(set(styles)) == len(styles) == 2
    distance = figures["fig11_trajectory_distance_b1.png"]
    top = max(max(line.get_ydata()) for line in distance.axes[1].lines)
    assert distance.axes[1].get_ylim()[0] >= top * 10.0 ** -(plots.DISTANCE_DECADES + 1)


def test_the_distance_floor_is_six_decades_below_the_largest_and_never_below_1e_16():
    from surrogate_nmpc.plots import DISTANCE_FLOOR, distance_floor

    assert distance_floor([0.0, 1e-3, 1e-20]) == pytest.approx(1e-9)
    assert distance_floor([0.0, 0.0]) == DISTANCE_FLOOR
    assert distance_floor([]) == DISTANCE_FLOOR
