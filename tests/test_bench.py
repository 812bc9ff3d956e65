"""The bench harness: matrices, isolated runs with time limits, resume, tables and figures, report."""

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_report_rebuilds, fake_distribution, needs, pythonpath_with, read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.bench.matrix import PAPER_MATRICES, expand, load_matrix, matrix_from_dict, select
from surrogate_nmpc.bench.report import load_records, write_report
from surrogate_nmpc.bench.runner import run_bench
from surrogate_nmpc.cli import main
from surrogate_nmpc.errors import ConfigError
from surrogate_nmpc.plots import trajectory_distance
from surrogate_nmpc.plugins import DISABLE_AUTOLOAD_ENV, load_registry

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


#: how long a test waits for something that must happen (never a bound on how fast it happens)
PATIENCE_S = 240


def bench_cli(*argv, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "surrogate_nmpc.cli", "bench", *argv], capture_output=True, text=True, **kwargs
    )


def wait_for(condition, what: str, process=None, patience_s: float = PATIENCE_S) -> None:
    deadline = time.monotonic() + patience_s
    while not condition():
        assert process is None or process.poll() is None, f"the bench ended before {what}"
        assert time.monotonic() < deadline, f"waited {patience_s} s for {what}"
        time.sleep(0.1)


def workers_writing(folder: Path) -> list[int]:
    """Pids of the bench workers that run a case below `folder` (read from /proc)."""
    pids = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
        except OSError:  # ended meanwhile
            continue
        if b"surrogate_nmpc.bench.worker" in args and any(a.startswith(os.fsencode(folder)) for a in args):
            pids.append(int(cmdline.parent.name))
    return pids


def steps_of(case_dir: Path) -> list[int]:
    path = case_dir / "steps.jsonl"
    return [s["k"] for s in read_jsonl(path)] if path.exists() else []


class Gated:
    """The test-only backend `test-gated` (tests/bench_components.py) as an installed plugin, for
    this process and every bench and worker it starts (they inherit PYTHONPATH). Its solves take
    `sleep_s`, wait for the file `release` after `free_solves`, or hold `hold_mb`. Benches started
    with `start` and workers left running below tmp_path are ended at teardown."""

    def __init__(self, tmp_path: Path, monkeypatch):
        folder = tmp_path / "plugin"
        folder.mkdir()
        source = Path(__file__).with_name("bench_components.py").read_text()
        fake_distribution(folder, "bench_components", "bench_components", source)
        monkeypatch.setenv("PYTHONPATH", pythonpath_with(folder))
        monkeypatch.delenv(DISABLE_AUTOLOAD_ENV, raising=False)
        monkeypatch.syspath_prepend(str(folder))
        self.tmp_path, self.release = tmp_path, tmp_path / "release"
        self.registry = load_registry()
        self.started: list[subprocess.Popen] = []

    def case(self, id: str, **options) -> dict:
        return {
            "id": id,
            "plant": "b1",
            "transcriber": "shooting",
            "backend": {"name": "test-gated", "options": options},
        }

    def toml_case(self, id: str, **options) -> str:
        inline = ", ".join(f"{key} = {json.dumps(value)}" for key, value in options.items())
        return (
            f'[[case]]\nid = "{id}"\nplant = "b1"\ntranscriber = "shooting"\n'
            f'backend = {{ name = "test-gated", options = {{ {inline} }} }}\n'
        )

    def start(self, *argv, hangup: signal.Handlers = signal.SIG_DFL) -> subprocess.Popen:
        """A bench in its own session, as from a terminal of its own: SIGHUP at its default whatever
        this test process inherited (a test run under `nohup` ignores it, and so would the bench),
        or ignored (`hangup=signal.SIG_IGN`) as `nohup` starts it. A child inherits the disposition."""
        previous = signal.signal(signal.SIGHUP, hangup)
        try:
            with (self.tmp_path / f"bench-{len(self.started)}.log").open("w") as log:
                process = subprocess.Popen(
                    [sys.executable, "-m", "surrogate_nmpc.cli", "bench", *argv],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
        finally:
            signal.signal(signal.SIGHUP, previous)
        self.started.append(process)
        return process

    def end_everything(self) -> None:
        for process in self.started:
            if process.poll() is None:
                process.kill()
                process.wait()
        for pid in workers_writing(self.tmp_path):
            with contextlib.suppress(ProcessLookupError):  # ended meanwhile
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def gated(tmp_path, monkeypatch):
    plugin = Gated(tmp_path, monkeypatch)
    yield plugin
    plugin.end_everything()


def test_builtin_matrices_expand_to_runnable_cases(registry):
    for name in PAPER_MATRICES:  # the scaling sweeps: test_scaling.py
        cases = expand(load_matrix(name), registry)
        assert len({c.id for c in cases}) == len(cases)
        assert sum(c.baseline for c in cases) == 1
        assert any(c.paper for c in cases)
    b3 = expand(load_matrix("b3"), registry)
    # issue 8: Benchmark 3's bench finishes in under two hours, every combination under its own limit
    assert all(c.time_limit_s for c in b3) and sum(c.time_limit_s for c in b3) < 2 * 3600
    assert sorted((c.approach, c.model) for c in b3 if c.paper) == [
        ("ECE-FS", "PICNN"),
        ("EFE", "PICNN"),
        ("direct transcription", "mechanistic"),
    ]
    b1 = {c.id: c for c in expand(load_matrix("b1"), registry)}
    # every Table 3 row of Benchmark 1 has a case carrying the paper's figures
    assert sorted((c.approach, c.model) for c in b1.values() if c.paper) == sorted(
        [
            ("direct transcription", "mechanistic"),
            ("ECE-FS", "PINN"),
            ("ECE-RS", "PINN"),
            ("EFE", "PINN"),
            ("ECE-FS", "PICNN"),
            ("EFE", "PICNN"),
            ("shooting", "mechanistic"),
            ("shooting", "PINN"),
            ("shooting", "PICNN"),
        ]
    )


def test_grid_keeps_only_compatible_combinations_and_select_filters(registry):
    matrix = matrix_from_dict(
        {
            "name": "g",
            "grid": [
                {
                    "plants": ["b1"],
                    "embeddings": ["mechanistic", "ece-fs"],
                    "backends": ["casadi-ipopt", "pyomo-cyipopt"],
                }
            ],
        },
        "test",
    )
    ids = [c.id for c in expand(matrix, registry)]
    # ece-fs needs a surrogate, so the grid without surrogates gives the two mechanistic cases only
    assert ids == ["b1-mechanistic-casadi-ipopt-direct", "b1-mechanistic-pyomo-cyipopt-direct"]
    cases = expand(matrix, registry)
    assert [c.id for c in select(cases, ["*pyomo*"], None)] == ["b1-mechanistic-pyomo-cyipopt-direct"]
    with pytest.raises(ConfigError, match="no bench case matches"):
        select(cases, ["nothing*"], None)


def test_grid_ids_are_short_readable_folder_names_and_cases_keep_the_full_options(registry):
    """Issue 17: an id embedded every option value (`pinn-model=train_pinn_hx-counterflow-pinn.json`)."""
    from surrogate_nmpc.bench.matrix import FOLDER_NAME, BenchCase

    long_a, long_b = "models/train_pinn_hx-counterflow-pinn.json", "models/other-pinn.json"
    matrix = matrix_from_dict(
        {
            "name": "ids",
            "grid": [
                {
                    "plants": ["b1"],
                    "surrogates": [
                        {"name": "pinn", "options": {"model": long_a}},
                        {"name": "pinn", "options": {"model": long_b}},
                    ],
                    "embeddings": ["efe", {"name": "efe", "options": {"derivatives": "dense"}}],
                    "backends": ["casadi-ipopt"],
                },
                {  # the same model in one list: nothing to tell apart, so the id leaves it out
                    "plants": ["b1"],
                    "surrogates": [{"name": "pinn", "options": {"model": long_a}}],
                    "embeddings": ["efe"],
                    "backends": ["scipy-slsqp"],
                    "transcribers": [{"name": "shooting", "options": {"derivatives": "finite-difference"}}],
                },
                {  # the same combination as the first case of the first grid: numbered
                    "plants": ["b1"],
                    "surrogates": [{"name": "pinn", "options": {"model": long_b}}],
                    "embeddings": ["efe"],
                    "backends": ["casadi-ipopt"],
                },
            ],
        },
        "test",
    )
    cases = expand(matrix, registry)
    assert [c.id for c in cases] == [
        "b1-pinn-model.1-efe-casadi-ipopt-direct",
        "b1-pinn-model.1-efe-derivatives=dense-casadi-ipopt-direct",
        "b1-pinn-model.2-efe-casadi-ipopt-direct",
        "b1-pinn-model.2-efe-derivatives=dense-casadi-ipopt-direct",
        "b1-pinn-efe-scipy-slsqp-shooting-derivatives=finite-difference",
        "b1-pinn-efe-casadi-ipopt-direct",
    ]
    assert all(FOLDER_NAME.fullmatch(c.id) for c in cases)
    # the full option set is in the case (cases.json and case.json are its model_dump)
    assert cases[2].experiment["surrogate"] == {"name": "pinn", "options": {"model": long_b}}
    assert cases[4].transcriber == "shooting" and cases[4].approach == "shooting"
    # a generated id that is made twice gets a number, an explicit one is still refused
    again = matrix_from_dict({"name": "x", "case": [{"plant": "b1"}, {"plant": "b1"}]}, "x.toml")
    assert [c.id for c in expand(again, registry)] == ["b1-mechanistic-direct", "b1-mechanistic-direct-2"]
    # a case reads back from its record (cases.json), transcriber included
    for case in (cases[0], cases[4]):
        assert BenchCase.model_validate(case.model_dump(mode="json")) == case


def test_rows_alike_but_for_a_model_file_are_told_apart_by_their_ids(tmp_path, registry):
    """Two PINN rows with different model files had the same cells, legend and ratio label."""
    from surrogate_nmpc.bench.report import table_rows, variant_ratios
    from surrogate_nmpc.bench.runner import CASES_FILE

    matrix = matrix_from_dict(
        {
            "name": "alike",
            "grid": [
                {
                    "plants": ["b1"],
                    "surrogates": [
                        {"name": "pinn", "options": {"model": "a/pinn.json"}},
                        {"name": "pinn", "options": {"model": "b/pinn.json"}},
                    ],
                    "embeddings": ["efe"],
                    "backends": ["casadi-ipopt"],
                }
            ],
        },
        "test",
    )
    cases = expand(matrix, registry)
    (tmp_path / CASES_FILE).write_text(json.dumps([c.model_dump(mode="json") for c in cases]))
    records = load_records(tmp_path)
    assert [r.label for r in records] == [f"PINN / EFE / casadi-ipopt / direct [{c.id}]" for c in cases]
    rows = table_rows(records)
    assert [row["id"] for row in rows] == [c.id for c in cases]
    for row in rows:
        row.update(avg_s=1.0, first_s=1.0)
    (ratio,) = variant_ratios(rows)
    assert (ratio["variant"], ratio["reference"]) == (cases[1].id, cases[0].id)


def test_the_baseline_is_the_marked_case_else_the_first_mechanistic_direct_case_on_the_default_backend(
    registry,
):
    dae = {"id": "dae", "plant": "b1", "backend": "pyomo-cyipopt", "transcriber": "direct-dae"}
    grid = {"plants": ["b1"], "backends": ["pyomo-cyipopt", "casadi-ipopt"]}

    def baselines(data):
        return [
            c.id for c in expand(matrix_from_dict({"name": "m", **data}, "m.toml"), registry) if c.baseline
        ]

    # the [[case]] comes first but is direct-dae: the grid's casadi-ipopt direct case is the baseline
    assert baselines({"case": [dae], "grid": [grid]}) == ["b1-mechanistic-casadi-ipopt-direct"]
    # no case on the default backend: the first mechanistic direct one; none at all: direct-dae
    assert baselines({"case": [dae], "grid": [{**grid, "backends": ["pyomo-cyipopt"]}]}) == [
        "b1-mechanistic-pyomo-cyipopt-direct"
    ]
    assert baselines({"case": [dae]}) == ["dae"]
    # marked on a case, or on a grid (its first case of the plant)
    assert baselines({"case": [{**dae, "baseline": True}], "grid": [grid]}) == ["dae"]
    assert baselines({"case": [dae], "grid": [{**grid, "baseline": True}]}) == [
        "b1-mechanistic-pyomo-cyipopt-direct"
    ]
    with pytest.raises(ConfigError, match="plant 'b1' has more than one baseline: dae, "):
        baselines({"case": [{**dae, "baseline": True}], "grid": [{**grid, "baseline": True}]})


def test_bad_matrices_are_refused_with_the_reason(tmp_path, registry):
    with pytest.raises(ConfigError, match="unknown bench 'b9'"):
        load_matrix("b9")
    with pytest.raises(ConfigError, match=r"case\.0\.embeding: unknown option"):
        matrix_from_dict({"name": "x", "case": [{"plant": "b1", "embeding": "efe"}]}, "x.toml")
    twice = {"name": "x", "case": [{"id": "a", "plant": "b1"}, {"id": "a", "plant": "b1"}]}
    with pytest.raises(ConfigError, match="used more than once: a"):
        expand(matrix_from_dict(twice, "x.toml"), registry)


def test_relative_model_paths_in_a_matrix_file_are_read_from_its_folder(tmp_path, registry):
    folder = tmp_path / "matrices"
    folder.mkdir()
    matrix = folder / "mine.toml"
    matrix.write_text(
        'name = "mine"\n[[case]]\nid = "rel"\nplant = "b1"\nembedding = "efe"\nbackend = "casadi-ipopt"\n'
        'surrogate = { name = "pinn", options = { model = "models/b1-pinn.json" } }\n'
        f'[[case]]\nid = "abs"\nplant = "b1"\nembedding = "efe"\nbackend = "casadi-ipopt"\n'
        f'surrogate = {{ name = "pinn", options = {{ model = "{tmp_path / "elsewhere.json"}" }} }}\n'
    )
    cases = {c.id: c for c in expand(load_matrix(str(matrix)), registry)}
    assert cases["rel"].experiment["surrogate"]["options"]["model"] == str(folder / "models" / "b1-pinn.json")
    assert cases["abs"].experiment["surrogate"]["options"]["model"] == str(tmp_path / "elsewhere.json")


@needs("pyomo", "cyipopt", "matplotlib")
def test_tiny_bench_writes_every_record_table_and_figure_and_report_rebuilds_them(tmp_path):
    matrix = tmp_path / "tiny.toml"
    matrix.write_text(TINY)
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text("12345\n")  # left by an earlier bench that was refused: not results
    proc = bench_cli(str(matrix), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "b1-dae: completed" in proc.stderr, proc.stderr[
        -2000:
    ]  # progress names each combination as it ends
    case_ids = ["b1-mechanistic-casadi-ipopt-direct", "b1-mechanistic-pyomo-cyipopt-direct", "b1-dae"]
    for case in case_ids:
        for name in ("steps.jsonl", "summary.json", "bench.json", "case.json"):
            assert (out / case / name).is_file(), (case, name)
        assert len(read_jsonl(out / case / "steps.jsonl")) == 3
    # scipy-slsqp needs the shooting transcriber: the grid left it out
    assert not (out / "b1-mechanistic-scipy-slsqp-direct").exists()
    table, ratios = (out / "table3.md").read_text().split("\n\n", 1)
    rows = [line for line in table.splitlines() if " | b1 | " in line]
    assert len(rows) == 3
    # explicit cases come first, but the baseline is the mechanistic direct case on the default
    # backend (issue 17: the pyomo.dae case was), and every row names its transcriber
    assert "| pyomo.dae | pyomo-cyipopt | direct-dae |" in rows[0] and "| 1461 |" in rows[0]
    assert "| 1.00x |" not in rows[0]
    assert "| casadi-ipopt | direct | mumps auto (MUMPS chooses) |" in rows[1] and "| 1.00x |" in rows[1]
    assert "| pyomo-cyipopt | direct |" in rows[2]
    # the two pyomo-cyipopt rows compared, their transcribers named
    assert "| pyomo-cyipopt | (direct) | pyomo.dae (direct-dae) |" in ratios, ratios
    csv_lines = (out / "table3.csv").read_text().splitlines()
    assert len(csv_lines) == 4 and csv_lines[0].startswith("id,benchmark,approach,model")
    # ours / paper on the row with the paper's figures (issue 19), empty cells elsewhere
    table = {row["id"]: row for row in csv.DictReader(csv_lines)}
    dae = table["b1-dae"]
    for ours, paper, ratio in (("avg_s", 0.120, "avg_vs_paper"), ("first_s", 0.273, "first_vs_paper")):
        assert dae[ratio].endswith("x") and float(dae[ratio][:-1]) == pytest.approx(
            float(dae[ours]) / paper, rel=1e-3, abs=0.006
        )
        assert all(row[ratio] == "" for id, row in table.items() if id != "b1-dae")
    for fig in ("fig9_solve_time_b1.png", "fig10_tracking_b1.png", "fig11_trajectory_distance_b1.png"):
        assert (out / fig).stat().st_size > 10_000
    assert_report_rebuilds(out, ("table3.md", "table3.csv"))
    # without --resume the folder is not overwritten
    again = bench_cli(str(matrix), "--out", str(out))
    assert again.returncode == 2 and "already holds bench results" in again.stderr


@needs("torch")
def test_failing_and_time_limited_combinations_are_recorded_and_the_others_complete(tmp_path, gated):
    """The hung case's first solve waits for a file that never appears, and the slow case's steps
    take 0.2 s each without end, so both meet their limits however fast or loaded the machine is."""
    matrix = matrix_from_dict(
        {
            "name": "mixed",
            "case": [
                {
                    "id": "broken",
                    "plant": "b1",
                    "surrogate": {"name": "pinn", "options": {"model": str(tmp_path / "none.json")}},
                    "embedding": "efe",
                    "backend": "casadi-ipopt",
                },
                {**gated.case("hung", free_solves=0, release=str(tmp_path / "never")), "time_limit_s": 1},
                {"id": "fine", "plant": "b1", "backend": "casadi-ipopt"},
                {**gated.case("slow", sleep_s=0.2), "time_limit_s": 2},
            ],
        },
        "test",
    )
    cases = {
        c.id: c.model_copy(update={"experiment": {**c.experiment, "steps": 4 if c.id == "fine" else 100_000}})
        for c in expand(matrix, gated.registry)
    }
    out = tmp_path / "out"
    # the runner kills "hung" 1 s past its limit; "slow" must stop itself, so its bench gives it all the time it needs
    outcomes = run_bench(
        [cases[i] for i in ("broken", "hung", "fine")], out, gated.registry, kill_grace_s=1, progress=False
    )
    outcomes |= run_bench(
        [cases["slow"]], out, gated.registry, resume=True, kill_grace_s=3600, progress=False
    )
    assert outcomes["broken"]["state"] == "failed" and "none.json" in outcomes["broken"]["message"]
    # killed by the runner once the limit and the grace have passed
    assert outcomes["hung"]["state"] == "time limit" and "overran" in outcomes["hung"]["message"]
    assert outcomes["hung"]["steps"] == 0
    # stopped by the worker between steps, with the steps it completed kept
    assert outcomes["slow"]["state"] == "time limit" and "between steps" in outcomes["slow"]["message"]
    assert (
        steps_of(out / "slow") == list(range(outcomes["slow"]["steps"]))
        and outcomes["slow"]["steps"] < 100_000
    )
    assert outcomes["fine"]["state"] == "completed" and outcomes["fine"]["steps"] == 4
    rows = {r.case.id: r.row() for r in load_records(out)}
    assert rows["slow"]["steps"] == outcomes["slow"]["steps"] and rows["fine"]["state"] == "completed"
    assert rows["hung"]["state"] == "time limit" and rows["broken"]["state"] == "failed"


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="resident memory is read from /proc")
def test_a_combination_past_the_memory_limit_is_stopped_and_resume_runs_it_on_under_a_larger_limit(
    tmp_path, gated
):
    """The case holds 400 MB and its first solve waits, so the 300 MB limit stops it for certain."""
    matrix = matrix_from_dict(
        {
            "name": "memory",
            "case": [gated.case("big", hold_mb=400, free_solves=0, release=str(gated.release))],
        },
        "test",
    )
    cases = [
        c.model_copy(update={"experiment": {**c.experiment, "steps": 5}})
        for c in expand(matrix, gated.registry)
    ]
    out = tmp_path / "out"
    outcome = run_bench(cases, out, gated.registry, memory_limit_mb=300, progress=False)["big"]
    assert outcome["state"] == "memory limit" and "limit 300 MB" in outcome["message"]
    assert json.loads((out / "big" / "bench.json").read_text())["state"] == "memory limit"
    # resumed under the same limit it is left alone; under a larger one it runs on to its last step
    assert (
        run_bench(cases, out, gated.registry, resume=True, memory_limit_mb=300, progress=False)["big"]
        == outcome
    )
    gated.release.touch()
    again = run_bench(cases, out, gated.registry, resume=True, memory_limit_mb=3000, progress=False)["big"]
    assert again["state"] == "completed" and steps_of(out / "big") == list(range(5)), again


@pytest.mark.parametrize("interrupt", ["ctrl-c", "hangup"])
def test_resume_reruns_nothing_finished_and_completes_the_interrupted_combination(tmp_path, gated, interrupt):
    """Ctrl-C in the terminal (SIGINT to the whole group) or a closed terminal (SIGHUP to the bench)
    stops the bench with its records written. The second case's third solve waits until the test
    lets it go on, so the interrupt finds it at exactly two steps."""
    matrix = tmp_path / "m.toml"
    matrix.write_text(
        'name = "m"\n'
        + gated.toml_case("first")
        + gated.toml_case("second", free_solves=2, release=str(gated.release))
    )
    out = tmp_path / "out"
    proc = gated.start(str(matrix), "--out", str(out), "--steps", "12", "--no-figures")
    wait_for(lambda: len(steps_of(out / "second")) >= 2, "the second case made two steps", proc)
    if interrupt == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        os.kill(proc.pid, signal.SIGHUP)
    assert proc.wait(PATIENCE_S) == 130
    first_outcome = json.loads((out / "first" / "bench.json").read_text())
    assert first_outcome["state"] == "completed"
    assert json.loads((out / "second" / "bench.json").read_text())["state"] == "interrupted"
    assert json.loads((out / "second" / "summary.json").read_text())["completed"] == "interrupted"
    assert steps_of(out / "second") == [0, 1] and not workers_writing(out)

    gated.release.touch()
    resumed = bench_cli(str(matrix), "--out", str(out), "--steps", "12", "--resume", "--no-figures")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "first" / "bench.json").read_text()) == first_outcome  # not re-run
    outcome = json.loads((out / "second" / "bench.json").read_text())
    assert outcome["state"] == "completed" and outcome["steps_this_run"] == 10
    assert steps_of(out / "second") == list(range(12))


def test_a_bench_started_with_nohup_outlives_a_hangup_and_completes(tmp_path, gated):
    """`nohup` asks the bench to outlive its terminal: SIGHUP, ignored, changes nothing (the kernel
    drops an ignored signal when it is sent, so the release below cannot come before it)."""
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\n' + gated.toml_case("only", free_solves=2, release=str(gated.release)))
    out = tmp_path / "out"
    proc = gated.start(str(matrix), "--out", str(out), "--steps", "4", "--no-figures", hangup=signal.SIG_IGN)
    wait_for(lambda: len(steps_of(out / "only")) >= 2, "the case made two steps", proc)
    os.kill(proc.pid, signal.SIGHUP)
    gated.release.touch()
    assert proc.wait(PATIENCE_S) == 0
    assert json.loads((out / "only" / "bench.json").read_text())["state"] == "completed"
    assert steps_of(out / "only") == [0, 1, 2, 3]


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="the test finds workers in /proc")
def test_a_bench_killed_by_sigkill_takes_its_worker_along_and_resume_runs_every_step_once(tmp_path, gated):
    """SIGKILL gives the bench no chance to stop its worker: the worker must end by itself, or the
    resumed bench's worker would write the same steps again."""
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\n' + gated.toml_case("only", free_solves=2, release=str(gated.release)))
    out = tmp_path / "out"
    proc = gated.start(str(matrix), "--out", str(out), "--steps", "8", "--no-figures")
    wait_for(lambda: len(steps_of(out / "only")) >= 2, "the case made two steps", proc)
    assert workers_writing(out)
    proc.kill()  # the bench alone, not its group (the worker runs in a session of its own anyway)
    proc.wait()
    wait_for(lambda: not workers_writing(out), "the worker to end with its bench", patience_s=60)

    gated.release.touch()
    resumed = bench_cli(str(matrix), "--out", str(out), "--steps", "8", "--resume", "--no-figures")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "only" / "bench.json").read_text())["state"] == "completed"
    assert steps_of(out / "only") == list(range(8))


def test_a_second_bench_on_the_same_folder_is_refused_naming_the_first(tmp_path, gated):
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\n' + gated.toml_case("only", free_solves=1, release=str(gated.release)))
    out = tmp_path / "out"
    first = gated.start(str(matrix), "--out", str(out), "--steps", "3", "--no-figures")
    wait_for(lambda: len(steps_of(out / "only")) >= 1, "the first bench's case made a step", first)
    second = bench_cli(
        str(matrix), "--out", str(out), "--steps", "3", "--resume", "--no-figures", timeout=PATIENCE_S
    )
    assert second.returncode == 2 and f"pid {first.pid}" in second.stderr
    assert len(second.stderr.splitlines()) == 1, second.stderr
    gated.release.touch()
    assert first.wait(PATIENCE_S) == 0
    assert steps_of(out / "only") == [0, 1, 2]


def bench_main(capsys, *argv) -> tuple[int, list[str]]:
    """Exit status and stderr lines of `surrogate-nmpc bench ARGV`, run in this process."""
    code = main(["bench", *argv, "--quiet", "--no-figures"])
    return code, capsys.readouterr().err.splitlines()


OK_CASE = '[[case]]\nid = "ok"\nplant = "b1"\n'
INPUT_ERRORS = {
    "steps 0": (OK_CASE, ["--steps", "0"], "--steps must be at least 1 (got 0)"),
    "negative steps": (OK_CASE, ["--steps", "-3"], "--steps must be at least 1 (got -3)"),
    "unknown plant": (
        OK_CASE + '[[case]]\nid = "x"\nplant = "b9"\n',
        [],
        "bench case 'x': unknown plant 'b9'",
    ),
    "unknown option": (
        OK_CASE + '[[case]]\nid = "x"\nplant = { name = "b1", options = { horizon = 3 } }\n',
        [],
        "bench case 'x': plant.options.horizon: unknown option",
    ),
    "no compatible combination": (
        OK_CASE + '[[grid]]\nplants = ["b1"]\nembeddings = ["ece-fs"]\nbackends = ["casadi-ipopt"]\n',
        [],
        "grid.0: none of its combinations is compatible",
    ),
    "unknown component in a grid": (
        OK_CASE + '[[grid]]\nplants = ["b1"]\nbackends = ["casadi-iptop"]\n',
        [],
        "grid.0: unknown backend 'casadi-iptop'",
    ),
    "path as id": (
        OK_CASE + '[[case]]\nid = "../escaped"\nplant = "b1"\n',
        [],
        "case.1.id: must be one folder name",
    ),
    "time limit 0": (OK_CASE, ["--time-limit", "0"], "--time-limit must be more than 0"),
    "negative time limit": (OK_CASE, ["--time-limit", "-5"], "--time-limit must be more than 0"),
    "memory limit 0": (OK_CASE, ["--memory-limit", "0"], "--memory-limit must be more than 0"),
    "negative memory limit": (OK_CASE, ["--memory-limit", "-1"], "--memory-limit must be more than 0"),
}


@pytest.mark.parametrize("error", INPUT_ERRORS)
def test_matrix_and_limit_errors_stop_the_bench_before_anything_runs(tmp_path, capsys, error):
    cases, argv, message = INPUT_ERRORS[error]
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\nsteps = 1\n' + cases)
    out = tmp_path / "bench" / "out"
    code, err = bench_main(capsys, str(matrix), "--out", str(out), *argv)
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "bench").exists() and not (tmp_path / "escaped").exists()


@pytest.mark.parametrize("bad", ["../../escaped", "/tmp/escaped", "a/b", "a\\b", ".", "..", "", "a b"])
def test_case_ids_and_matrix_names_must_be_single_folder_names(bad):
    with pytest.raises(ConfigError, match=r"case\.0\.id: must be one folder name"):
        matrix_from_dict({"name": "m", "case": [{"id": bad, "plant": "b1"}]}, "m.toml")
    with pytest.raises(ConfigError, match=r"m\.toml: name: must be one folder name"):
        matrix_from_dict({"name": bad, "case": [{"plant": "b1"}]}, "m.toml")
    assert matrix_from_dict({"name": "b1.v-2_x", "case": [{"id": "B1-pinn_2.0", "plant": "b1"}]}, "m.toml")


@pytest.mark.parametrize("where", ["a file", "under a file", "not writable"])
@pytest.mark.skipif(
    not os.path.isdir("/proc/self"), reason="a read-only folder that root cannot write either: /proc"
)
def test_an_out_folder_that_cannot_be_written_is_refused_in_one_line(tmp_path, capsys, where):
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\nsteps = 1\n' + OK_CASE)
    (tmp_path / "file").write_text("")
    out = {
        "a file": tmp_path / "file",
        "under a file": tmp_path / "file" / "out",
        "not writable": "/proc/bench-out",
    }[where]
    code, err = bench_main(capsys, str(matrix), "--out", str(out))
    assert code == 2 and len(err) == 1 and "--out" in err[0], err
    assert (tmp_path / "file").read_text() == ""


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


def test_ratios_to_a_zero_or_missing_reference_are_empty_cells_not_an_error():
    from surrogate_nmpc.bench.report import variant_ratios

    row = {"benchmark": "b1", "approach": "EFE", "model": "PINN", "backend": "casadi-ipopt"}
    ratios = variant_ratios(
        [
            {**row, "variant": "a", "avg_s": 0.0, "first_s": float("nan")},
            {**row, "variant": "b", "avg_s": 0.2, "first_s": 0.4},
        ]
    )
    assert len(ratios) == 1 and np.isnan(ratios[0]["avg_ratio"]) and np.isnan(ratios[0]["first_ratio"])


def test_ctrl_c_before_the_bench_wrote_anything_exits_130(tmp_path, capsys, monkeypatch):
    from surrogate_nmpc.bench import runner

    def interrupted(case, registry):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "preflight", interrupted)
    matrix = tmp_path / "m.toml"
    matrix.write_text('name = "m"\nsteps = 1\n' + OK_CASE)
    code, err = bench_main(capsys, str(matrix), "--out", str(tmp_path / "out"))
    assert code == 130 and err[-1].startswith("interrupted"), err


@needs("matplotlib")
def test_the_tracking_figure_marks_a_monitored_output_and_draws_no_setpoint_for_it(tmp_path, monkeypatch):
    from surrogate_nmpc import plots
    from surrogate_nmpc.records.json_files import write_json

    matrix = matrix_from_dict(
        {
            "name": "m",
            "steps": 2,
            "case": [{"id": "mon", "plant": {"name": "b2", "options": {"weight_t_out": 0}}}],
        },
        "m.toml",
    )
    (case,) = expand(matrix, load_registry())
    out = tmp_path / "out"
    build(case.experiment).run(out / case.id)
    write_json(out / "cases.json", [case.model_dump(mode="json")])
    figures = {}

    def keep(fig, path):
        figures[path.name] = fig
        return path

    monkeypatch.setattr(plots, "save_figure", keep)
    write_report(out)
    c_out, t_out = figures["fig10_tracking_b2.png"].axes[:2]  # then the inputs
    assert [line.get_label() for line in c_out.lines][0] == "setpoint"
    assert "setpoint" not in [line.get_label() for line in t_out.lines]
    assert t_out.get_ylabel().endswith("(monitored)")
    assert any("monitored only" in text.get_text() for text in t_out.get_legend().get_texts())
    legend = [text.get_text() for text in c_out.get_legend().get_texts()]
    assert "mechanistic / direct transcription / direct" in legend, legend  # the transcriber is named


@needs("pyomo", "cyipopt", "omlt", "torch")
def test_a_build_refused_for_its_size_leaves_a_summary_and_a_one_line_message(tmp_path, registry):
    matrix = matrix_from_dict(
        {
            "name": "big",
            "steps": 2,
            "case": [
                {
                    "id": "rs",
                    "plant": "b1",
                    "surrogate": "pinn",
                    "embedding": {"name": "ece-rs", "options": {"max_hessian_terms": 10}},
                    "backend": "pyomo-cyipopt",
                }
            ],
        },
        "test",
    )
    outcome = run_bench(expand(matrix, registry), tmp_path / "out", registry, progress=False)["rs"]
    summary = json.loads((tmp_path / "out" / "rs" / "summary.json").read_text())
    assert summary["completed"] == "failed" and "symbolic Hessian" in summary["failure"]
    assert outcome["state"] == "failed" and outcome["message"] == summary["failure"]
    assert "Traceback" not in (tmp_path / "out" / "rs" / "log.txt").read_text()


def test_rows_alike_but_for_the_backend_are_compared_with_each_other():
    """pyomo-casadi's rows against pyomo-cyipopt's: the same model, variant and transcriber, another backend."""
    from surrogate_nmpc.bench.report import backend_ratios, markdown_ratios

    row = {"benchmark": "b1", "approach": "ECE-FS", "model": "PINN", "transcriber": "direct"}
    rows = [
        {
            **row,
            "variant": "forward-pass init",
            "backend": "pyomo-cyipopt",
            "avg_s": 2.0,
            "first_s": 4.0,
            "median_s": 2.0,
        },
        {
            **row,
            "variant": "cold start",
            "backend": "pyomo-cyipopt",
            "avg_s": 3.0,
            "first_s": 9.0,
            "median_s": 3.0,
        },
        {
            **row,
            "variant": "forward-pass init",
            "backend": "pyomo-casadi",
            "avg_s": 1.0,
            "first_s": 3.0,
            "median_s": 0.5,
        },
        {
            **row,
            "variant": "forward-pass init",
            "backend": "pyomo-casadi",
            "avg_s": 1.5,
            "first_s": 3.0,
            "median_s": 1.5,
        },
    ]
    (ratio,) = [r for r in backend_ratios(rows) if r["avg_ratio"] == 0.5]
    assert (ratio["backend"], ratio["reference"], ratio["variant"]) == (
        "pyomo-casadi",
        "pyomo-cyipopt",
        "forward-pass init",
    )
    assert ratio["first_ratio"] == 0.75 and ratio["median_ratio"] == 0.25
    assert (
        len(backend_ratios(rows)) == 2
    )  # the cold start has no other backend; same-backend rows are not compared
    assert "| pyomo-casadi | forward-pass init | pyomo-cyipopt | 0.50x | 0.75x | 0.25x |" in markdown_ratios(
        [ratio]
    )


def test_the_fastest_matrix_holds_every_paper_row_once_beside_our_fastest_combination(registry):
    """`bench fastest` (issue 19): each Table 3 row of the three benchmarks appears once with the paper's
    figures, on a combination of the same plant, approach and model, so "ours / paper" compares them."""
    fastest = expand(load_matrix("fastest"), registry)
    assert len({c.id for c in fastest}) == len(fastest)
    assert sum(c.baseline for c in fastest) == 3  # one per plant
    ours = sorted((c.experiment["plant"]["name"], c.approach, c.model, c.paper) for c in fastest if c.paper)
    paper_rows = sorted(
        (c.experiment["plant"]["name"], c.approach, c.model, c.paper)
        for name in PAPER_MATRICES
        for c in expand(load_matrix(name), registry)
        if c.paper
    )
    assert ours == paper_rows
