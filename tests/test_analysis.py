"""Records to analyse (load_run, load_bench, steps.csv), a summary's provenance and `plot`."""

from __future__ import annotations

import csv
import json
import sys

import pytest
from conftest import read_jsonl
from test_cli import run_cli

from surrogate_nmpc.cli import main
from surrogate_nmpc.results import load_run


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
    from surrogate_nmpc import results

    before = set(sys.modules)
    results.provenance()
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
