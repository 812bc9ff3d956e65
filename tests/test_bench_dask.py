"""Benches on a real Dask cluster (`--executor dask-local:N` and `dask:ADDRESS`): the records are
those of the local executor, a worker that dies mid-case crashes only that case, `--resume` runs it.
Every bench runs as a subprocess with a timeout, and every cluster and bench is killed at teardown."""

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import needs, read_jsonl
from test_bench import PATIENCE_S, Gated, bench_cli, bench_main, steps_of, wait_for

pytestmark = needs("distributed", "psutil")

#: four short closed loops of the fast combination, told apart by their horizons
FOUR = 'name = "four"\nsteps = 2\n' + "".join(
    f'[[case]]\nid = "p{p}"\nbackend = "casadi-ipopt"\n'
    f'plant = {{ name = "b1", options = {{ prediction_horizon = {p}, control_horizon = 2 }} }}\n'
    for p in (3, 4, 5, 6)
)


def case_processes(case_id: str) -> list:
    """The processes (psutil) that run the bench case `case_id`, wherever its folder is."""
    import psutil

    found = []
    for process in psutil.process_iter(["cmdline"]):
        args = process.info["cmdline"] or []
        if "surrogate_nmpc.bench.worker" in args and args[-1].endswith(f"/{case_id}"):
            found.append(process)
    return found


def kill_group(process: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()


@pytest.fixture
def scheduler(tmp_path):
    """A Dask scheduler and two single-threaded workers on 127.0.0.1, each in a session of its own
    (the scheduler keeps its default allowed-failures); yields the scheduler's address."""
    file = tmp_path / "scheduler.json"
    started = []
    dask = [sys.executable, "-m"]
    with (tmp_path / "cluster.log").open("w") as log:
        started.append(
            subprocess.Popen(
                [*dask, "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0"]
                + ["--no-dashboard", "--scheduler-file", str(file)],
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        )
        try:
            wait_for(file.exists, "the scheduler to start", started[0])
            for _ in range(2):
                started.append(
                    subprocess.Popen(
                        [*dask, "distributed.cli.dask_worker", "--scheduler-file", str(file)]
                        + ["--nthreads", "1", "--memory-limit", "0", "--no-dashboard"],
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        start_new_session=True,
                    )
                )
            yield json.loads(file.read_text())["address"]
        finally:
            for process in reversed(started):
                kill_group(process)


@pytest.fixture
def gated(tmp_path, monkeypatch):
    plugin = Gated(tmp_path, monkeypatch)
    yield plugin
    for process in plugin.started:  # a dask-local cluster's workers are in its bench's group
        kill_group(process)
    plugin.end_everything()


def test_a_dask_local_cluster_writes_the_records_of_the_local_executor(tmp_path):
    matrix = tmp_path / "four.toml"
    matrix.write_text(FOUR)
    outs = {ex: tmp_path / ex.replace(":", "-") for ex in ("local", "dask-local:2")}
    for executor, out in outs.items():
        jobs = ["--jobs", "2"] if executor == "local" else []
        proc = bench_cli(
            str(matrix), "--out", str(out), "--executor", executor, *jobs, "--no-figures", timeout=PATIENCE_S
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert "p6: completed (2/2 steps" in proc.stderr  # progress as on the local executor
    local, dask = outs.values()
    for case in ("p3", "p4", "p5", "p6"):
        names = {path.name for path in (local / case).iterdir()}
        assert {"steps.jsonl", "summary.json", "case.json", "log.txt", "bench.json"} <= names
        assert {path.name for path in (dask / case).iterdir()} == names
        here, there = read_jsonl(local / case / "steps.jsonl"), read_jsonl(dask / case / "steps.jsonl")
        assert [s["k"] for s in there] == [s["k"] for s in here] == [0, 1]
        for a, b in zip(here, there):
            np.testing.assert_allclose(b["u"], a["u"], rtol=0, atol=1e-10)
        outcome = json.loads((dask / case / "bench.json").read_text())
        assert outcome["state"] == "completed" and outcome["host"] == socket.gethostname()
        assert outcome["worker"].startswith("tcp://127.0.0.1:")
    # the report reads them alike: one row per case, completed
    rows = [line for line in (dask / "table3.md").read_text().splitlines() if line.startswith("| p")]
    assert len(rows) == 4 and all(row.endswith("| completed |") for row in rows)


def test_a_worker_killed_mid_case_crashes_that_case_only_and_resume_runs_it(tmp_path, gated, scheduler):
    """The hung case's second solve waits for a file, so it is mid-case when its worker is killed;
    Dask reschedules it (the scheduler allows failures), and the rerun reports the crash instead."""
    executor = f"dask:{scheduler}"
    hung = f"hung{os.getpid()}"
    matrix = tmp_path / "m.toml"
    matrix.write_text(
        'name = "m"\n'
        + gated.toml_case("one")
        + gated.toml_case(hung, free_solves=1, release=str(gated.release))
        + gated.toml_case("two")
    )
    out = tmp_path / "out"
    proc = gated.start(str(matrix), "--out", str(out), "--steps", "3", "--executor", executor, "--no-figures")

    def mid_case() -> bool:
        running = case_processes(hung)
        return bool(running) and len(steps_of(Path(running[0].cmdline()[-1]))) >= 1

    wait_for(mid_case, "the hung case made a step", proc)
    dask_worker = case_processes(hung)[0].parent()
    dask_worker.kill()
    assert proc.wait(PATIENCE_S) == 1
    outcome = json.loads((out / hung / "bench.json").read_text())
    assert outcome["state"] == "crashed" and "died" in outcome["message"], outcome
    done = {case: json.loads((out / case / "bench.json").read_text()) for case in ("one", "two")}
    assert all(o["state"] == "completed" and o["steps"] == 3 for o in done.values()), done
    wait_for(lambda: not case_processes(hung), "the case's process to end with its worker", patience_s=60)

    gated.release.touch()
    resumed = bench_cli(
        str(matrix), "--out", str(out), "--steps", "3", "--executor", executor, "--resume", "--no-figures",
        timeout=PATIENCE_S,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    outcome = json.loads((out / hung / "bench.json").read_text())
    assert outcome["state"] == "completed" and steps_of(out / hung) == [0, 1, 2]
    assert {case: json.loads((out / case / "bench.json").read_text()) for case in done} == done  # not re-run


def test_ctrl_c_stops_a_dask_local_bench_with_its_records_and_resume_continues(tmp_path, gated):
    """Ctrl-C reaches the bench's whole process group, its dask-local workers included: the running
    case must still be stopped by the bench and send back its steps, and the cluster must close."""
    hung = f"held{os.getpid()}"
    matrix = tmp_path / "m.toml"
    matrix.write_text(
        'name = "m"\n'
        + gated.toml_case("one")
        + gated.toml_case(hung, free_solves=1, release=str(gated.release))
    )
    out = tmp_path / "out"
    proc = gated.start(
        str(matrix), "--out", str(out), "--steps", "3", "--executor", "dask-local:2", "--no-figures"
    )

    def mid_case() -> bool:
        running = case_processes(hung)
        return bool(running) and len(steps_of(Path(running[0].cmdline()[-1]))) >= 1

    wait_for(mid_case, "the held case made a step", proc)
    wait_for(lambda: (out / "one" / "bench.json").exists(), "the other case to finish", proc)
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(PATIENCE_S) == 130
    outcome = json.loads((out / hung / "bench.json").read_text())
    assert outcome["state"] == "interrupted" and steps_of(out / hung) == [0], outcome
    assert json.loads((out / "one" / "bench.json").read_text())["state"] == "completed"
    wait_for(lambda: not case_processes(hung), "the case's process to end", patience_s=60)
    wait_for(lambda: not _alive_in_group(proc.pid), "the cluster to close with its bench", patience_s=60)

    gated.release.touch()  # any executor continues it
    resumed = bench_cli(
        str(matrix), "--out", str(out), "--steps", "3", "--resume", "--no-figures", timeout=PATIENCE_S
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert steps_of(out / hung) == [0, 1, 2]


def _alive_in_group(group: int) -> list:
    """The processes of a process group that still run (an ended one may wait to be reaped)."""
    import psutil

    alive = []
    for process in psutil.process_iter():
        with contextlib.suppress(psutil.Error, ProcessLookupError):  # ended meanwhile
            if os.getpgid(process.pid) == group and process.status() != psutil.STATUS_ZOMBIE:
                alive.append(process)
    return alive


EXECUTOR_ERRORS = {
    "unknown": (
        ["--executor", "spark"],
        "--executor must be local, dask:ADDRESS or dask-local:N (got 'spark')",
    ),
    "no address": (["--executor", "dask:"], "--executor must be local, dask:ADDRESS or dask-local:N"),
    "no workers": (["--executor", "dask-local:0"], "dask-local:N needs a number of workers N of at least 1"),
    "jobs": (["--executor", "dask-local:2", "--jobs", "2"], "--jobs is for --executor local"),
    "no scheduler": (["--executor", "dask:tcp://127.0.0.1:9"], "no Dask scheduler answered there"),
}


@pytest.mark.parametrize("error", EXECUTOR_ERRORS)
def test_bad_executors_are_refused_in_one_line_before_anything_is_written(tmp_path, capsys, error):
    import dask
    import distributed  # noqa: F401  its defaults loaded first, or leaving the `set` below would drop them

    argv, message = EXECUTOR_ERRORS[error]
    matrix = tmp_path / "m.toml"
    matrix.write_text(FOUR)
    out = tmp_path / "out"
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        code, err = bench_main(capsys, str(matrix), "--out", str(out), *argv)
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not out.exists() or [path.name for path in out.iterdir()] == [".lock"]  # no records


def test_without_dask_the_dask_executors_say_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed
    matrix = tmp_path / "m.toml"
    matrix.write_text(FOUR)
    code, err = bench_main(capsys, str(matrix), "--out", str(tmp_path / "out"), "--executor", "dask-local:2")
    assert code == 2 and err == [
        "surrogate-nmpc: error: --executor dask-local:2 needs Dask's distributed scheduler: pip install 'surrogate-nmpc[dask]'"
    ], err


def test_workers_with_several_threads_are_named_in_a_warning(caplog, monkeypatch):
    """Cases on such a worker run side by side and their timings compete: the bench says so."""
    from surrogate_nmpc.bench.dask_executor import _check_workers
    from surrogate_nmpc.progress import logger

    monkeypatch.setattr(logger, "propagate", True)  # an earlier CLI call in this process turned it off

    class Scheduler:
        def __init__(self, workers):
            self.workers = workers

        def scheduler_info(self):
            return {"workers": self.workers}

    with caplog.at_level("WARNING", logger="surrogate_nmpc"):
        _check_workers(
            Scheduler({"tcp://a:1": {"nthreads": 4}, "tcp://b:1": {"nthreads": 1}}), "tcp://s:8786"
        )
        assert "tcp://a:1 (4)" in caplog.text and "tcp://b:1" not in caplog.text
        assert "--nthreads 1" in caplog.text
        caplog.clear()
        _check_workers(Scheduler({"tcp://b:1": {"nthreads": 1}}), "tcp://s:8786")
        assert not caplog.text
        _check_workers(Scheduler({}), "tcp://s:8786")
        assert "has no workers yet" in caplog.text


def test_a_task_that_fails_on_its_worker_is_a_crashed_case_with_the_reason(tmp_path, monkeypatch, registry):
    """Say the library is missing on a worker: the task raises there, and the bench records why."""
    from distributed import Client, LocalCluster

    from surrogate_nmpc.bench import dask_executor
    from surrogate_nmpc.bench.matrix import expand, matrix_from_dict

    def missing(*args):
        raise ModuleNotFoundError("No module named 'surrogate_nmpc'\nmore")

    monkeypatch.setattr(dask_executor, "run_case_on_worker", missing)
    (case,) = expand(matrix_from_dict({"name": "m", "case": [{"id": "x", "plant": "b1"}]}, "m"), registry)
    (tmp_path / "x").mkdir()
    outcomes = {}
    with (
        LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        dask_executor.run_on_dask(client, [(case, 2, None)], tmp_path, outcomes, None, 60.0, None)
    assert outcomes["x"]["state"] == "crashed" and outcomes["x"]["steps"] == 0
    assert outcomes["x"]["message"] == (
        "the Dask task failed: ModuleNotFoundError: No module named 'surrogate_nmpc'"
    )
    assert json.loads((tmp_path / "x" / "bench.json").read_text())["state"] == "crashed"
