"""Run records nobody can lose: no overwriting, one writer per folder, consistent counts, resumes
only of the same configuration, and one-line errors before the expensive work."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import fake_distribution, pythonpath_with, read_jsonl
from test_cli import run_cli

from surrogate_nmpc import build
from surrogate_nmpc.backends.ipopt_options import reported_iterations
from surrogate_nmpc.config import experiment_config
from surrogate_nmpc.errors import ConfigError, OutputInUseError, ProblemTooLargeError, RecordError, SolveError
from surrogate_nmpc.output_lock import OutputLock
from surrogate_nmpc.records.run_folder import config_differences


def test_run_into_a_folder_holding_a_run_is_refused_unless_resumed_or_overwritten(tmp_path):
    out = str(tmp_path / "run")
    assert run_cli("run", "b1", "--steps", "3", "--out", out, "--quiet").returncode == 0
    before = (tmp_path / "run" / "steps.jsonl").read_text()
    again = run_cli("run", "b1", "--steps", "3", "--out", out, "--quiet")
    assert again.returncode == 2 and "building" not in again.stderr
    error = again.stderr.strip()
    assert len(error.splitlines()) == 1
    assert "already holds a run (b1 / mechanistic / casadi-ipopt / direct, 3 of 3 steps, completed)" in error
    assert "--resume" in error and "--overwrite" in error
    assert (tmp_path / "run" / "steps.jsonl").read_text() == before
    both = run_cli("run", "b1", "--out", out, "--resume", "--overwrite")
    assert both.returncode == 2 and "give one of them" in both.stderr
    resumed = run_cli("run", "b1", "--steps", "5", "--out", out, "--quiet", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert [s["k"] for s in read_jsonl(tmp_path / "run" / "steps.jsonl")] == [0, 1, 2, 3, 4]
    replaced = run_cli("run", "b1", "--steps", "2", "--out", out, "--quiet", "--overwrite")
    assert replaced.returncode == 0, replaced.stderr
    assert [s["k"] for s in read_jsonl(tmp_path / "run" / "steps.jsonl")] == [0, 1]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["n_steps"] == 2


def test_an_overwriting_run_whose_first_solve_fails_leaves_the_earlier_run_intact(tmp_path):
    build({"plant": "b1", "steps": 3}).run(tmp_path)
    before = {name: (tmp_path / name).read_text() for name in ("steps.jsonl", "summary.json")}
    failing = build(
        {
            "plant": "b1",
            "steps": 3,
            "fail_on_solve_error": True,
            "backend": {"name": "casadi-ipopt", "options": {"max_iter": 1}},
        }
    )
    with pytest.raises(SolveError, match="step 0"):
        failing.run(tmp_path, overwrite=True)
    assert {name: (tmp_path / name).read_text() for name in before} == before
    with pytest.raises(ConfigError, match="already holds a run"):  # the library API refuses too
        failing.run(tmp_path)


def test_a_second_process_is_refused_while_the_first_holds_the_folder_and_admitted_once_it_died(tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from surrogate_nmpc.output_lock import OutputLock; "
            f"OutputLock({str(out)!r}).acquire(); print('held', flush=True); sys.stdin.read()",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        refused = run_cli("run", "b1", "--steps", "2", "--out", str(out), "--quiet")
        assert refused.returncode == 2
        assert f"is in use by another surrogate-nmpc process (pid {holder.pid})" in refused.stderr
        with pytest.raises(OutputInUseError, match=str(holder.pid)):
            OutputLock(out).acquire()
    finally:
        holder.kill()  # a SIGKILL leaves no stale lock: the kernel releases it
        holder.wait()
    admitted = run_cli("run", "b1", "--steps", "2", "--out", str(out), "--quiet")
    assert admitted.returncode == 0, admitted.stderr
    assert len(read_jsonl(out / "steps.jsonl")) == 2


def test_a_sigterm_while_a_step_is_written_leaves_summary_and_file_in_agreement(tmp_path, monkeypatch):
    """The signal arrives between counting a step and writing it (the old order): both must agree."""
    loop = build({"plant": "b1", "steps": 8})
    from surrogate_nmpc.records import recorder

    original, lines = recorder.append_line, []

    def signal_on_fifth_line(fd, path, line):
        lines.append(line)
        if len(lines) == 5:
            os.kill(os.getpid(), signal.SIGTERM)
        return original(fd, path, line)

    monkeypatch.setattr(recorder, "append_line", signal_on_fifth_line)
    with pytest.raises(KeyboardInterrupt):
        loop.run(tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] == "interrupted"
    assert summary["n_steps"] == len(read_jsonl(tmp_path / "steps.jsonl")) == 5


def test_resume_with_another_configuration_is_refused_with_the_differences(tmp_path):
    build({"plant": "b1", "steps": 2}).run(tmp_path)
    other = build(
        {
            "plant": {"name": "b1", "options": {"control_horizon": 5}},
            "steps": 4,
            "backend": {"name": "casadi-ipopt", "options": {"tol": 1e-6}},
        }
    )
    with pytest.raises(ConfigError) as error:
        other.run(tmp_path, resume=True)
    message = str(error.value)
    assert "plant.options.control_horizon: recorded 10, now 5" in message
    assert "backend.options.tol: recorded 1e-08, now 1e-06" in message
    assert "steps: recorded" not in message  # a resumed run may run more steps
    summary = build({"plant": "b1", "steps": 4}).run(tmp_path, resume=True)  # the same settings continue
    assert summary["n_steps"] == 4


def test_a_corrupt_line_in_the_middle_of_the_records_is_one_line_naming_it(tmp_path):
    out = tmp_path / "run"
    build({"plant": "b1", "steps": 4}).run(out)
    lines = (out / "steps.jsonl").read_text().splitlines(keepends=True)
    lines[1] = lines[1][:40] + "\n"
    (out / "steps.jsonl").write_text("".join(lines))
    with pytest.raises(RecordError, match=r"steps.jsonl line 2 is not valid JSON"):
        build({"plant": "b1", "steps": 6}).run(out, resume=True)
    proc = run_cli("run", "b1", "--steps", "6", "--out", str(out), "--resume", "--quiet")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "line 2" in proc.stderr
    lines[1] = json.dumps({"k": 7}) + "\n"  # valid JSON, but not the step that belongs there
    (out / "steps.jsonl").write_text("".join(lines))
    with pytest.raises(RecordError, match="line 2 is not a step record"):
        build({"plant": "b1", "steps": 6}).run(out, resume=True)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"control_horizon": 41}, "control_horizon (41) cannot exceed prediction_horizon (40)"),
        ({"prediction_horizon": True}, "prediction_horizon: Value error, a boolean is not a number"),
        ({"c_bounds": [1.0, 0.1]}, "c_bounds: the lower bound 1.0 is above the upper bound 0.1"),
        ({"flow_bounds": [0.0, True]}, "flow_bounds: Value error, a boolean is not a number"),
    ],
)
def test_settings_the_controller_would_silently_change_are_refused(options, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        build({"plant": {"name": "b1", "options": options}})
    with pytest.raises(ConfigError, match="steps: Value error, a boolean"):
        experiment_config({"plant": "b1", "steps": True})


def test_reversed_bounds_on_the_command_line_are_one_line(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text('[plant]\nname = "b2"\n[plant.options]\nt_bounds = [320.0, 300.0]\n')
    proc = run_cli("run", "--config", str(config), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        proc.stderr.count("\n") == 1
        and "t_bounds: the lower bound 320.0 is above the upper bound 300.0" in proc.stderr
    )


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_an_unavailable_linear_solver_or_unknown_ipopt_option_is_refused_at_build(backend):
    if backend == "pyomo-cyipopt":
        pytest.importorskip("cyipopt")
    with pytest.raises(
        ConfigError, match=r"linear_solver 'ma57' is not available in this Ipopt; available: mumps"
    ):
        build({"plant": "b1", "backend": {"name": backend, "options": {"linear_solver": "ma57"}}})
    with pytest.raises(ConfigError, match="'foo_bar' is not among the solver options passed through"):
        build({"plant": "b1", "backend": {"name": backend, "options": {"options": {"foo_bar": 1}}}})
    with pytest.raises(ConfigError, match="Ipopt refused the options: "):
        build(
            {"plant": "b1", "backend": {"name": backend, "options": {"options": {"mu_strategy": "sideways"}}}}
        )


def test_iteration_counts_the_solver_did_not_report_are_recorded_as_none():
    assert reported_iterations("Invalid_Option", 1383643824) is None  # CasADi's uninitialised counter
    assert reported_iterations("Solve_Succeeded", None) is None
    assert reported_iterations("Maximum_Iterations_Exceeded", 3000) == 3000


def test_out_that_is_a_file_is_refused_before_the_build(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for out in (blocker, blocker / "below"):
        proc = run_cli("run", "b1", "--out", str(out))
        assert proc.returncode == 2 and "building" not in proc.stderr
        assert f"--out {out}: {blocker} is a file, not a folder" in proc.stderr


def test_out_with_a_name_longer_than_the_filesystem_allows_is_one_line_before_the_build(tmp_path):
    out = tmp_path / ("r" * 300) / "b1"
    proc = run_cli("run", "b1", "--out", str(out))
    assert proc.returncode == 2 and "building" not in proc.stderr and "Traceback" not in proc.stderr
    assert (
        proc.stderr.count("\n") == 1
        and "the name rrrrrrrrrrrrrrrr... is 300 bytes, longer than" in proc.stderr
    )


def strict_json(text: str):
    """JSON as a strict parser reads it: NaN, Infinity and -Infinity are no JSON."""

    def refuse(token):
        raise ValueError(f"{token} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_summary_and_steps_are_strict_json_with_null_for_a_figure_that_has_no_value(tmp_path):
    summary = build(
        {"plant": {"name": "b1", "options": {"prediction_horizon": 4, "control_horizon": 2}}, "steps": 1}
    ).run(tmp_path)
    assert (
        summary["solve_time_avg_s"] != summary["solve_time_avg_s"]
    )  # NaN in Python: no step after the first
    written = strict_json((tmp_path / "summary.json").read_text())
    assert written["solve_time_avg_s"] is None and written["solve_time_median_s"] is None
    assert written["solve_time_first_s"] == summary["solve_time_first_s"] and written["n_steps"] == 1
    assert [strict_json(line)["k"] for line in (tmp_path / "steps.jsonl").read_text().splitlines()] == [0]


def test_non_finite_numbers_anywhere_in_a_record_are_written_as_null(tmp_path):
    import numpy as np

    from surrogate_nmpc.records.json_files import write_json

    data = {
        "a": float("nan"),
        "b": [1.5, float("inf"), np.float64("-inf")],
        "c": np.array([np.nan, 2.0]),
        "d": "NaN",
    }
    write_json(tmp_path / "x.json", data)
    assert strict_json((tmp_path / "x.json").read_text()) == {
        "a": None,
        "b": [1.5, None, None],
        "c": [None, 2.0],
        "d": "NaN",
    }


def test_ctrl_c_during_the_build_exits_130_without_a_traceback(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    marker = tmp_path / "building"
    fake_distribution(
        site,
        "slowbuild",
        "slowbuild_plugin",
        (
            "import pathlib, time\n"
            "from surrogate_nmpc import hookimpl\n"
            "from surrogate_nmpc.transcribers.direct import DirectTranscriber\n"
            "class SlowBuild(DirectTranscriber):\n"
            "    NAME = 'slow-build'\n"
            "    def build(self, *args):\n"
            f"        pathlib.Path({str(marker)!r}).touch()\n"
            "        time.sleep(600)\n"
            "@hookimpl\ndef surrogate_nmpc_register_transcribers():\n    return [SlowBuild]\n"
        ),
    )
    env = {**os.environ, "PYTHONPATH": pythonpath_with(site)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "surrogate_nmpc.cli",
            "run",
            "b1",
            "--transcriber",
            "slow-build",
            "--out",
            str(tmp_path / "out"),
        ],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert proc.poll() is None and time.monotonic() < deadline, (
            proc.stderr.read() if proc.poll() is not None else "no build"
        )
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in stderr and "interrupted" in stderr


def test_running_out_of_memory_while_building_says_what_was_built(monkeypatch):
    from surrogate_nmpc.assembly import assemble
    from surrogate_nmpc.controller import ClosedLoop
    from surrogate_nmpc.plugins import load_registry

    experiment = assemble(experiment_config({"plant": "b1"}), load_registry())

    def exhausted(*args):
        raise MemoryError

    monkeypatch.setattr(experiment.transcriber, "build", exhausted)
    with pytest.raises(
        ProblemTooLargeError,
        match=r"ran out of memory building b1 / mechanistic / casadi-ipopt / direct: "
        r"40 prediction steps of 10 states and 2 inputs .* try a shorter",
    ):
        ClosedLoop(experiment)


@pytest.mark.parametrize(
    "failure",
    [MemoryError(), RuntimeError('Error in Function::factory for "nlp_hess_l" [MXFunction]: std::bad_alloc')],
)
def test_an_allocation_failure_during_a_build_is_one_line_with_a_summary_on_disk(
    tmp_path, capsys, monkeypatch, failure
):
    """Issue 17: CasADi's std::bad_alloc came out as a raw traceback and left no run folder."""
    from surrogate_nmpc.cli import main
    from surrogate_nmpc.transcribers.direct import DirectTranscriber

    def exhausted(*args):
        raise failure

    monkeypatch.setattr(DirectTranscriber, "build", exhausted)
    out = tmp_path / "run"
    assert main(["run", "b1", "--steps", "3", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ran out of memory building b1 / mechanistic" in err[0], err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] == "failed" and summary["failure"] in err[0]
    assert summary["n_steps"] == 0 and summary["config"]["plant"]["name"] == "b1"
    assert not (out / "steps.jsonl").exists()


def test_a_runtime_error_that_is_no_allocation_failure_is_not_called_one(monkeypatch):
    from surrogate_nmpc.transcribers.direct import DirectTranscriber

    def broken(*args):
        raise RuntimeError("something else")

    monkeypatch.setattr(DirectTranscriber, "build", broken)
    with pytest.raises(RuntimeError, match="something else"):
        build({"plant": "b1"})


def test_a_resume_killed_before_its_first_new_step_keeps_every_recorded_step(tmp_path, monkeypatch):
    """The recorded steps are never rewritten on resume: a kill at any moment keeps them."""
    from surrogate_nmpc.records import recorder

    build({"plant": "b1", "steps": 5}).run(tmp_path)
    before = (tmp_path / "steps.jsonl").read_text()
    with (tmp_path / "steps.jsonl").open("a") as fh:
        fh.write('{"k": 5, "t"')  # cut short by an earlier kill: cut off, the rest kept

    def killed(self, step):
        raise KeyboardInterrupt  # the kill arrives as the first line is about to be written

    monkeypatch.setattr(recorder.RunRecorder, "_write", killed)
    with pytest.raises(KeyboardInterrupt):
        build({"plant": "b1", "steps": 8}).run(tmp_path, resume=True)
    assert (tmp_path / "steps.jsonl").read_text() == before
    assert json.loads((tmp_path / "summary.json").read_text())["n_steps"] == 5


def test_resume_on_other_weights_under_the_same_model_path_is_refused(tmp_path):
    pytest.importorskip("torch")
    from safetensors.numpy import load_file, save_file

    from surrogate_nmpc.surrogates.model_file import model_paths
    from surrogate_nmpc.surrogates.neural import shipped_model

    weights, meta = model_paths(shipped_model("b1", "pinn"))
    mine = tmp_path / "model"
    mine.mkdir()
    (mine / weights.name).write_bytes(weights.read_bytes())
    (mine / meta.name).write_text(meta.read_text())
    config = {
        "plant": "b1",
        "steps": 4,
        "surrogate": {"name": "pinn", "options": {"model": str(mine / meta.name)}},
        "embedding": "efe",
    }
    build({**config, "steps": 2}).run(tmp_path / "run")
    tensors = load_file(str(mine / weights.name))
    name = sorted(tensors)[0]
    tensors[name] = tensors[name] * (1 + 1e-6)  # retrained in place, say
    save_file(tensors, str(mine / weights.name))
    metadata = json.loads((mine / meta.name).read_text())
    metadata["weights"]["sha256"] = hashlib.sha256((mine / weights.name).read_bytes()).hexdigest()
    (mine / meta.name).write_text(json.dumps(metadata))
    with pytest.raises(
        ConfigError, match=r"surrogate\.model\.weights_sha256: recorded '[0-9a-f]+', now '[0-9a-f]+'"
    ):
        build(config).run(tmp_path / "run", resume=True)


def test_resume_for_fewer_steps_than_recorded_is_refused(tmp_path):
    build({"plant": "b1", "steps": 4}).run(tmp_path)
    with pytest.raises(ConfigError, match="cannot resume .* for 2 steps: it holds 4 already"):
        build({"plant": "b1", "steps": 4}).run(tmp_path, n_steps=2, resume=True)


def test_only_the_step_count_and_plugin_versions_may_change_on_resume():
    recorded = {"steps": 5, "plant": {"name": "x", "origin": "x 1.0", "options": {"steps": 1, "origin": "a"}}}
    current = {"steps": 9, "plant": {"name": "x", "origin": "x 1.1", "options": {"steps": 2, "origin": "b"}}}
    assert config_differences(recorded, current) == [
        "plant.options.origin: recorded 'a', now 'b'",
        "plant.options.steps: recorded 1, now 2",
    ]


def test_a_run_recorded_before_a_component_gained_an_option_resumes_while_it_is_at_its_default(tmp_path):
    """An upgrade that adds an option (the pinn's `allow_config_mismatch`) must not make every older run
    folder refuse `--resume` with 'recorded (unset), now False'; a value other than the default does."""
    build({"plant": "b1", "surrogate": "pinn", "embedding": "efe", "steps": 2}).run(tmp_path)
    summary_file = tmp_path / "summary.json"
    summary = json.loads(summary_file.read_text())
    del summary["config"]["surrogate"]["options"]["allow_config_mismatch"]  # as written before it existed
    summary_file.write_text(json.dumps(summary))
    changed = {"name": "pinn", "options": {"allow_config_mismatch": True}}
    with pytest.raises(
        ConfigError, match=r"surrogate.options.allow_config_mismatch: recorded '\(unset\)', now True"
    ):
        build({"plant": "b1", "surrogate": changed, "embedding": "efe", "steps": 3}).run(
            tmp_path, resume=True
        )
    resumed = build({"plant": "b1", "surrogate": "pinn", "embedding": "efe", "steps": 3}).run(
        tmp_path, resume=True
    )
    assert resumed["n_steps"] == 3


def test_ripopt_refuses_the_ipopt_options_it_does_not_take():
    pytest.importorskip("pyomo_ripopt")
    import shutil

    if shutil.which("ipopt"):
        pytest.skip("an ipopt executable is on PATH: pyomo-nl uses it, not ripopt")
    with pytest.raises(ConfigError, match="ripopt has no linear_solver"):
        build({"plant": "b1", "backend": {"name": "pyomo-nl", "options": {"linear_solver": "ma57"}}})


@pytest.mark.parametrize("left", ["an empty steps file", "a torn first line"])
def test_a_run_killed_before_its_first_step_is_resumed_from_the_start(tmp_path, left):
    """What a kill can leave before anything was recorded is no run to refuse or to lose."""
    (tmp_path / "steps.jsonl").write_text("" if left == "an empty steps file" else '{"k": 0, "t"')
    summary = build({"plant": "b1", "steps": 2}).run(tmp_path, resume=True)
    assert summary["n_steps"] == 2 and [s["k"] for s in read_jsonl(tmp_path / "steps.jsonl")] == [0, 1]


def test_a_new_run_writes_its_summary_before_its_steps_file(tmp_path, monkeypatch):
    """A kill between the two leaves a summary and no steps: resumable, never steps without a summary."""
    from surrogate_nmpc.records import recorder

    seen = []
    original = recorder.write_json
    monkeypatch.setattr(
        recorder,
        "write_json",
        lambda path, data, **kw: (
            seen.append((tmp_path / "steps.jsonl").exists()),
            original(path, data, **kw),
        ),
    )
    build({"plant": "b1", "steps": 1}).run(tmp_path)
    assert seen[0] is False


def test_a_step_record_holds_its_status_as_the_enum_written_and_read_back_as_its_value(tmp_path):
    from surrogate_nmpc.records.run_folder import prepare_run_folder
    from surrogate_nmpc.status import SolveStatus

    loop, seen = build({"plant": "b1", "steps": 2}), []
    loop.run(tmp_path, on_step=seen.append)
    assert all(isinstance(step.status, SolveStatus) for step in seen)
    lines = read_jsonl(tmp_path / "steps.jsonl")
    assert [line["status"] for line in lines] == [step.status.value for step in seen]

    def resumed():
        return prepare_run_folder(
            tmp_path, loop.experiment.resolved, resume=True, defaults=loop.experiment.option_defaults
        )

    assert [step.status for step in resumed()] == [step.status for step in seen]
    lines[1]["status"] = "splendid"  # no status of the vocabulary
    (tmp_path / "steps.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    with pytest.raises(RecordError, match="line 2 is not a step record .unknown status 'splendid'"):
        resumed()
