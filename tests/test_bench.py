"""The bench harness: matrices, isolated runs with time limits, resume, tables and figures, report."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import needs, read_jsonl
from surrogate_nmpc import build
from surrogate_nmpc.bench.matrix import BUILTIN_MATRICES, expand, load_matrix, matrix_from_dict, select
from surrogate_nmpc.bench.report import load_records, trajectory_distance, write_report
from surrogate_nmpc.bench.runner import run_bench
from surrogate_nmpc.errors import ConfigError

TINY = """
name = "tiny"
steps = 3

[[grid]]
plants = ["b1"]
backends = ["casadi-ipopt", "pyomo-cyipopt", "scipy-slsqp"]

[[case]]
id = "b1-dae"
variant = "pyomo.dae"
plant = "b1"
backend = "pyomo-cyipopt"
transcriber = "direct-dae"
paper = { avg_s = 0.120, first_s = 0.273, variables = 1461 }
"""


def bench_cli(*argv, **kwargs):
    return subprocess.run([sys.executable, "-m", "surrogate_nmpc.cli", "bench", *argv], capture_output=True, text=True, **kwargs)


def test_builtin_matrices_expand_to_runnable_cases(registry):
    for name in BUILTIN_MATRICES:
        cases = expand(load_matrix(name), registry)
        assert len({c.id for c in cases}) == len(cases)
        assert sum(c.baseline for c in cases) == 1
        assert any(c.paper for c in cases)
    b3 = expand(load_matrix("b3"), registry)
    # issue 8: Benchmark 3's bench finishes in under two hours, every combination under its own limit
    assert all(c.time_limit_s for c in b3) and sum(c.time_limit_s for c in b3) < 2 * 3600
    assert sorted((c.approach, c.model) for c in b3 if c.paper) == [
        ("ECE-FS", "PICNN"), ("EFE", "PICNN"), ("direct transcription", "mechanistic")]
    b1 = {c.id: c for c in expand(load_matrix("b1"), registry)}
    # every Table 3 row of Benchmark 1 has a case carrying the paper's figures
    assert sorted((c.approach, c.model) for c in b1.values() if c.paper) == sorted([
        ("direct transcription", "mechanistic"), ("ECE-FS", "PINN"), ("ECE-RS", "PINN"), ("EFE", "PINN"),
        ("ECE-FS", "PICNN"), ("EFE", "PICNN"), ("shooting", "mechanistic"), ("shooting", "PINN"), ("shooting", "PICNN"),
    ])


def test_grid_keeps_only_compatible_combinations_and_select_filters(registry):
    matrix = matrix_from_dict({"name": "g", "grid": [{"plants": ["b1"], "embeddings": ["mechanistic", "ece-fs"],
                                                      "backends": ["casadi-ipopt", "pyomo-cyipopt"]}]}, "test")
    ids = [c.id for c in expand(matrix, registry)]
    # ece-fs needs a surrogate, so the grid without surrogates gives the two mechanistic cases only
    assert ids == ["b1-mechanistic-casadi-ipopt-direct", "b1-mechanistic-pyomo-cyipopt-direct"]
    cases = expand(matrix, registry)
    assert [c.id for c in select(cases, ["*pyomo*"], None)] == ["b1-mechanistic-pyomo-cyipopt-direct"]
    with pytest.raises(ConfigError, match="no bench case matches"):
        select(cases, ["nothing*"], None)


def test_bad_matrices_are_refused_with_the_reason(tmp_path, registry):
    with pytest.raises(ConfigError, match="unknown bench 'b9'"):
        load_matrix("b9")
    with pytest.raises(ConfigError, match=r"case\.0\.embeding: unknown option"):
        matrix_from_dict({"name": "x", "case": [{"plant": "b1", "embeding": "efe"}]}, "x.toml")
    twice = {"name": "x", "case": [{"id": "a", "plant": "b1"}, {"id": "a", "plant": "b1"}]}
    with pytest.raises(ConfigError, match="used more than once: a"):
        expand(matrix_from_dict(twice, "x.toml"), registry)


@needs("pyomo", "cyipopt", "matplotlib")
def test_tiny_bench_writes_every_record_table_and_figure_and_report_rebuilds_them(tmp_path):
    matrix = tmp_path / "tiny.toml"
    matrix.write_text(TINY)
    out = tmp_path / "out"
    proc = bench_cli(str(matrix), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "b1-dae: completed" in proc.stderr, proc.stderr[-2000:]  # progress names each combination as it ends
    case_ids = ["b1-mechanistic-casadi-ipopt-direct", "b1-mechanistic-pyomo-cyipopt-direct", "b1-dae"]
    for case in case_ids:
        for name in ("steps.jsonl", "summary.json", "bench.json", "case.json"):
            assert (out / case / name).is_file(), (case, name)
        assert len(read_jsonl(out / case / "steps.jsonl")) == 3
    # scipy-slsqp needs the shooting transcriber: the grid left it out
    assert not (out / "b1-mechanistic-scipy-slsqp-direct").exists()
    table, ratios = (out / "table3.md").read_text().split("\n\n", 1)
    rows = [line for line in table.splitlines() if line.startswith("| b1 |")]
    assert len(rows) == 3
    # explicit cases come first, so the pyomo.dae case is the baseline; it carries the paper's figures
    assert "| pyomo.dae |" in rows[0] and "| 1461 |" in rows[0] and "| 1.00x |" in rows[0]
    assert "| pyomo-cyipopt |  | pyomo.dae |" in ratios  # the two pyomo-cyipopt rows compared
    csv_lines = (out / "table3.csv").read_text().splitlines()
    assert len(csv_lines) == 4 and csv_lines[0].startswith("benchmark,approach,model")
    for fig in ("fig9_solve_time_b1.png", "fig10_tracking_b1.png", "fig11_trajectory_distance_b1.png"):
        assert (out / fig).stat().st_size > 10_000
    before = {name: (out / name).read_text() for name in ("table3.md", "table3.csv")}
    for name in before:
        (out / name).unlink()
    rep = subprocess.run([sys.executable, "-m", "surrogate_nmpc.cli", "report", str(out), "--no-figures"],
                         capture_output=True, text=True)
    assert rep.returncode == 0, rep.stderr
    assert {name: (out / name).read_text() for name in before} == before
    # without --resume the folder is not overwritten
    again = bench_cli(str(matrix), "--out", str(out))
    assert again.returncode == 2 and "already holds bench results" in again.stderr


@needs("torch")
def test_failing_and_time_limited_combinations_are_recorded_and_the_others_complete(tmp_path, registry):
    matrix = matrix_from_dict({"name": "mixed", "case": [
        {"id": "broken", "plant": "b1", "surrogate": {"name": "pinn", "options": {"model": str(tmp_path / "none.json")}},
         "embedding": "efe", "backend": "casadi-ipopt"},
        {"id": "slow", "plant": "b1", "backend": "casadi-ipopt", "time_limit_s": 6},
        {"id": "hung", "plant": "b1", "transcriber": {"name": "shooting", "options": {"derivatives": "finite-difference"}},
         "backend": "scipy-slsqp", "time_limit_s": 1},
        {"id": "fine", "plant": "b1", "backend": "casadi-ipopt"},
    ]}, "test")
    steps = {"fine": 4, "slow": 100_000}  # "slow" cannot finish in 6 s; "hung" is still in its first solve at 6 s
    cases = [c.model_copy(update={"experiment": {**c.experiment, "steps": steps.get(c.id, 100)}})
             for c in expand(matrix, registry)]
    outcomes = run_bench(cases, tmp_path / "out", registry, kill_grace_s=5, progress=False)
    assert outcomes["broken"]["state"] == "failed" and "none.json" in outcomes["broken"]["message"]
    # stopped by the worker between steps, with the steps it completed kept
    assert outcomes["slow"]["state"] == "time limit" and "between steps" in outcomes["slow"]["message"]
    assert 0 < outcomes["slow"]["steps"] < 100_000
    assert len(read_jsonl(tmp_path / "out" / "slow" / "steps.jsonl")) == outcomes["slow"]["steps"]
    # killed by the runner once the limit and the grace have passed
    assert outcomes["hung"]["state"] == "time limit" and "overran" in outcomes["hung"]["message"]
    assert outcomes["fine"]["state"] == "completed" and outcomes["fine"]["steps"] == 4
    rows = {r.case.id: r.row() for r in load_records(tmp_path / "out")}
    assert rows["slow"]["steps"] == outcomes["slow"]["steps"] and rows["fine"]["state"] == "completed"


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="resident memory is read from /proc")
def test_a_combination_past_the_memory_limit_is_stopped_and_recorded(tmp_path, registry):
    matrix = matrix_from_dict({"name": "memory", "case": [{"id": "big", "plant": "b1", "backend": "casadi-ipopt"}]}, "test")
    cases = [c.model_copy(update={"experiment": {**c.experiment, "steps": 100_000}}) for c in expand(matrix, registry)]
    outcome = run_bench(cases, tmp_path / "out", registry, memory_limit_mb=60, progress=False)["big"]
    assert outcome["state"] == "memory limit" and "limit 60 MB" in outcome["message"]
    assert outcome["steps"] < 100_000
    assert json.loads((tmp_path / "out" / "big" / "bench.json").read_text())["state"] == "memory limit"


def test_resume_reruns_nothing_finished_and_completes_the_interrupted_combination(tmp_path):
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\n[[case]]\nid = "first"\nplant = "b1"\n'
                      '[[case]]\nid = "second"\nplant = "b1"\ntranscriber = "shooting"\nbackend = "scipy-slsqp"\n')
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "surrogate_nmpc.cli", "bench", str(matrix), "--out", str(out),
                             "--steps", "12", "--no-figures"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    second = out / "second" / "steps.jsonl"
    deadline = time.monotonic() + 240
    while not (second.exists() and len(second.read_text().splitlines()) >= 2):
        assert proc.poll() is None and time.monotonic() < deadline, "the bench ended before it could be interrupted"
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in the terminal reaches the whole group
    proc.communicate(timeout=60)
    assert proc.returncode == 130
    first_outcome = json.loads((out / "first" / "bench.json").read_text())
    assert first_outcome["state"] == "completed"
    assert json.loads((out / "second" / "bench.json").read_text())["state"] == "interrupted"
    done = len(read_jsonl(second))
    assert 2 <= done < 12

    resumed = bench_cli(str(matrix), "--out", str(out), "--steps", "12", "--resume", "--no-figures")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "first" / "bench.json").read_text()) == first_outcome  # not re-run
    outcome = json.loads((out / "second" / "bench.json").read_text())
    assert outcome["state"] == "completed" and outcome["steps_this_run"] == 12 - done
    assert [s["k"] for s in read_jsonl(second)] == list(range(12))


def test_controller_resume_continues_the_same_closed_loop(tmp_path):
    """A run stopped after 4 steps and resumed ends where an uninterrupted run ends."""
    whole = build({"plant": "b1", "steps": 8}).run(tmp_path / "whole")
    loop = build({"plant": "b1", "steps": 8})
    loop.run(tmp_path / "parts", n_steps=4)
    with (tmp_path / "parts" / "steps.jsonl").open("a") as fh:
        fh.write('{"k": 4, "t": 0.4, "setp')  # a line cut short by a kill is dropped
    summary = loop.run(tmp_path / "parts", resume=True)
    assert summary["completed"] == "completed" and summary["n_steps"] == whole["n_steps"] == 8
    a, b = read_jsonl(tmp_path / "whole" / "steps.jsonl"), read_jsonl(tmp_path / "parts" / "steps.jsonl")
    assert [s["k"] for s in b] == list(range(8))
    np.testing.assert_allclose([s["u"] for s in b], [s["u"] for s in a], atol=1e-6)
    np.testing.assert_allclose([s["x"] for s in b], [s["x"] for s in a], atol=1e-6)


def test_controller_stops_at_its_deadline_between_steps(tmp_path):
    summary = build({"plant": "b1", "steps": 50}).run(tmp_path, deadline=time.monotonic())
    assert summary["completed"] == "time limit" and summary["n_steps"] == 0
    assert summary["peak_rss_mb"] > 10


def test_trajectory_distance_is_zero_for_a_run_against_itself_and_positive_otherwise():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.1, 1.0, size=(20, 1, 10))
    factor = np.full((1, 10), 0.9)
    assert np.all(trajectory_distance(x, x, factor) == 0)
    y = x.copy()
    y[5:, 0, 3] += 0.09
    d = trajectory_distance(x, y, factor)
    assert np.all(d[:5] == 0) and np.allclose(d[5:], 0.01)
    assert len(trajectory_distance(x, y[:7], factor)) == 7  # compared over the common steps


def test_report_of_a_folder_without_records_says_so(tmp_path):
    with pytest.raises(ConfigError, match="holds no bench records"):
        write_report(tmp_path)


def test_the_matrix_example_in_the_docs_expands(registry):
    """The custom-matrix example of docs/benchmarks.md is valid and names the combinations it says."""
    from pathlib import Path

    import tomllib

    text = (Path(__file__).parents[1] / "docs" / "benchmarks.md").read_text()
    example = text.split("### Your own matrix", 1)[1].split("```toml", 1)[1].split("```", 1)[0]
    cases = {c.id: c for c in expand(matrix_from_dict(tomllib.loads(example), "docs"), registry)}
    assert "cstr-cascade-mechanistic-casadi-ipopt-direct" in cases
    assert "cstr-cascade-mechanistic-scipy-slsqp-shooting-derivatives=exact" in cases
    assert cases["cascade-nl"].variant == "nl-file solver" and cases["cascade-nl"].backend == "pyomo-nl"
    assert not any(i.endswith("scipy-slsqp-direct") for i in cases)
