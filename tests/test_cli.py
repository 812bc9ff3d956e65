"""`surrogate-nmpc run` end to end, as a user calls it."""

import json
import os
import re
import subprocess
import sys

import pytest
from conftest import pythonpath_with, read_jsonl

from surrogate_nmpc.errors import ConfigError


def run_cli(*argv, pythonpath=None):
    """The CLI in a fresh process; `pythonpath` goes in front of the inherited PYTHONPATH (e.g. fake installed plugins)."""
    env = os.environ.copy()
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath_with(pythonpath)
    return subprocess.run(
        [sys.executable, "-m", "surrogate_nmpc.cli", *argv], capture_output=True, text=True, env=env
    )


def test_run_writes_records_and_prints_a_summary(tmp_path):
    proc = run_cli("run", "b1", "--steps", "4", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "average solve (after first)" in proc.stdout and "430 / 410" in proc.stdout
    assert "closed loop" in proc.stderr  # the progress bar
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert [s["k"] for s in steps] == [0, 1, 2, 3]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n_steps"] == 4 and summary["config"]["embedding"]["name"] == "mechanistic"


def test_a_run_whose_solves_failed_says_so_in_its_last_line_and_summary(tmp_path):
    """Every step runs on the controller's fallback when every solve fails; `completed` alone would hide
    it, so the summary's `failure` and the last line count the failures, and the exit status is 1."""
    proc = run_cli("run", "b1", "--steps", "2", "--set", "backend.options.max_iter=1", "--out", str(tmp_path))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] == "completed" and summary["n_failed"] == 2
    assert summary["failure"].startswith("2 of 2 solves failed (max_iterations x2)")
    assert proc.stderr.strip().splitlines()[-1] == f"completed, but {summary['failure']}"
    assert proc.returncode == 1
    ok = run_cli("run", "b1", "--steps", "1", "--out", str(tmp_path / "ok"), "--quiet")
    assert ok.returncode == 0 and ok.stderr == "", ok.stderr
    assert json.loads((tmp_path / "ok" / "summary.json").read_text())["failure"] is None


def test_run_from_a_toml_file_with_cli_overrides(tmp_path):
    cfg = tmp_path / "exp.toml"
    cfg.write_text('steps = 10\n[plant]\nname = "b2"\n[plant.options]\ncontrol_horizon = 4\n')
    out = tmp_path / "out"
    proc = run_cli("run", "--config", str(cfg), "--steps", "2", "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_steps"] == 2
    assert summary["config"]["plant"]["options"]["control_horizon"] == 4
    assert summary["n_variables"] == 41 * 20 + 4 * 4


def test_third_party_plant_runs_in_closed_loop(tmp_path):
    """The plugin distribution in plugins/cstr-cascade, installed by the set-up, reaches its setpoints."""
    proc = run_cli("run", "cstr-cascade", "--out", str(tmp_path), "--quiet")
    assert proc.returncode == 0, proc.stderr
    steps = read_jsonl(tmp_path / "steps.jsonl")
    y = [s["y"][0] for s in steps]
    assert abs(y[19] - 0.5) < 0.01 and abs(y[39] - 0.7) < 0.01
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["plant"]["origin"] == "surrogate-nmpc-cstr-cascade 0.1.0"


def test_sigterm_stops_a_run_cleanly_with_its_records(tmp_path):
    """A scheduler's SIGTERM ends a run like Ctrl-C: steps kept, summary says interrupted, status 130."""
    import signal
    import time

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "surrogate_nmpc.cli",
            "run",
            "b1",
            "--steps",
            "100000",
            "--out",
            str(tmp_path),
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    steps = tmp_path / "steps.jsonl"
    deadline = time.monotonic() + 120
    while not (steps.exists() and len(steps.read_text().splitlines()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, (
            proc.stderr.read() if proc.poll() is not None else "slow"
        )
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] == "interrupted" and summary["n_steps"] == len(read_jsonl(steps)) >= 3


def test_run_takes_plant_options_and_a_one_off_model_file_on_the_command_line(tmp_path):
    from surrogate_nmpc.cli import build_parser
    from surrogate_nmpc.cli.run import experiment_dict
    from surrogate_nmpc.errors import ConfigError

    cfg = tmp_path / "exp.toml"
    cfg.write_text('[plant]\nname = "b1"\n[plant.options]\nk = 3\n')
    parser = build_parser()
    args = parser.parse_args(
        ["run", "--config", str(cfg), "--surrogate", "pinn", "--surrogate-model", "m/b1-pinn.json"]
        + [
            "--set",
            "plant.options.k=2",
            "--set",
            "plant.options.setpoint_changes=[[5, 0.3]]",
            "--set",
            "steps=4",
        ]
    )
    data = experiment_dict(args)
    assert data["plant"] == {"name": "b1", "options": {"k": 2, "setpoint_changes": [[5, 0.3]]}}
    assert (
        data["surrogate"] == {"name": "pinn", "options": {"model": "m/b1-pinn.json"}} and data["steps"] == 4
    )
    args = parser.parse_args(["run", "b1", "--surrogate-model", "m.json"])
    try:
        experiment_dict(args)
    except ConfigError as exc:
        assert "--surrogate-model needs a surrogate" in str(exc)
    else:
        raise AssertionError("a model file without a surrogate was taken")
    proc = run_cli("run", "b1", "--set", "plant.options.k=fast", "--steps", "1", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "plant.options.k:" in proc.stderr


def test_version_and_python_dash_m():
    from surrogate_nmpc import __version__

    proc = subprocess.run(
        [sys.executable, "-m", "surrogate_nmpc", "--version"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and proc.stdout.strip() == f"surrogate-nmpc {__version__}", proc.stderr


def test_a_redirected_run_writes_a_few_plain_lines_and_quiet_none(tmp_path):
    """stderr is a pipe here, not a terminal: no bar, no carriage returns, a line per ~10 %."""
    proc = run_cli("run", "b1", "--steps", "30", "--out", str(tmp_path / "a"))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert "\r" not in proc.stderr and len(lines) < 20, proc.stderr
    assert any(line.startswith("closed loop: started (30 steps)") for line in lines)
    assert lines[-1].startswith("closed loop: 30/30 steps") and lines[-1].endswith("done")
    assert "average solve (after first)" in proc.stdout  # the result stays on stdout
    quiet = run_cli("-q", "run", "b1", "--steps", "2", "--out", str(tmp_path / "b"))
    assert quiet.returncode == 0 and quiet.stderr == "" and quiet.stdout == "", quiet.stderr


def test_quiet_and_verbose_set_the_library_logger_level():
    import logging

    from surrogate_nmpc.cli import build_parser
    from surrogate_nmpc.progress import configure_logging

    logger = logging.getLogger("surrogate_nmpc")
    parser = build_parser()
    for argv, level in (
        (["run", "b1"], logging.INFO),
        (["-q", "run", "b1"], logging.WARNING),
        (["run", "b1", "--quiet"], logging.WARNING),
        (["run", "b1", "-v"], logging.DEBUG),
        (["--verbose", "list-plugins"], logging.DEBUG),
    ):
        args = parser.parse_args(argv)
        configure_logging(-1 if args.quiet else 1 if args.verbose else 0)
        assert logger.level == level, argv
    configure_logging(0)


def _resolved(argv):
    from surrogate_nmpc.assembly import check_experiment
    from surrogate_nmpc.cli import build_parser
    from surrogate_nmpc.cli.run import experiment_dict
    from surrogate_nmpc.config import experiment_config
    from surrogate_nmpc.plugins import load_registry

    checked = check_experiment(
        experiment_config(experiment_dict(build_parser().parse_args(argv))), load_registry()
    )
    return {kind: (entry.name, options.model_dump(mode="json")) for kind, (entry, options) in checked.items()}


def test_set_values_are_read_as_toml_and_reach_the_resolved_config():
    from surrogate_nmpc.config import parse_value

    resolved = _resolved(
        ["run", "b1"]
        + ["--set", "plant.options.prediction_horizon=20", "--set", "backend.options.tol=1e-6"]
        + ["--set", "backend.options.linear_solver=mumps", "--set", "plant.options.c_bounds=[0.2, 0.9]"]
        + ["--set", 'backend.options.options={ "mu_init" = 0.01 }']
    )
    plant, backend = resolved["plant"][1], resolved["backend"][1]
    assert plant["prediction_horizon"] == 20 and type(plant["prediction_horizon"]) is int
    assert backend["tol"] == 1e-6 and type(backend["tol"]) is float
    assert backend["linear_solver"] == "mumps" and plant["c_bounds"] == [0.2, 0.9]
    assert backend["options"] == {"mu_init": 0.01}
    assert [parse_value(t) for t in ("true", '"20"', "null", '{"a": 1}', "net.onnx", "2026-01-01")] == [
        True,
        "20",
        None,
        {"a": 1},
        "net.onnx",
        "2026-01-01",
    ]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--steps", "3", "--set", "steps=5"], "--steps 3 and --set steps=5 both set steps"),
        (["--backend", "casadi-ipopt", "--set", "backend.name=pyomo-nl"], "--backend casadi-ipopt and --set"),
        (
            ["--surrogate", "pinn", "--surrogate-model", "a.json", "--set", "surrogate.options.model=b.json"],
            "--surrogate-model a.json and --set surrogate.options.model=b.json both set",
        ),
    ],
)
def test_a_key_set_by_its_own_flag_and_by_set_is_refused(argv, message):
    from surrogate_nmpc.cli import build_parser
    from surrogate_nmpc.cli.run import experiment_dict

    with pytest.raises(ConfigError, match=re.escape(message)):
        experiment_dict(build_parser().parse_args(["run", "b1", *argv]))


def test_a_component_replaced_on_the_command_line_drops_the_files_options(tmp_path):
    """`--backend casadi-ipopt` over a file's `pyomo-nl` table used to fail on `backend.options.solver`."""
    cfg = tmp_path / "exp.toml"
    cfg.write_text(
        '[plant]\nname = "b1"\n[backend]\nname = "pyomo-nl"\noptions = { solver = "ipopt", tol = 1e-5 }\n'
    )
    resolved = _resolved(["run", "--config", str(cfg), "--backend", "casadi-ipopt"])
    assert resolved["backend"] == ("casadi-ipopt", _resolved(["run", "b1"])["backend"][1])  # defaults
    assert _resolved(["run", "--config", str(cfg), "--backend", "pyomo-nl"])["backend"][1]["tol"] == 1e-5
    cfg.write_text(
        '[plant]\nname = "b1"\n[embedding]\nname = "efe"\n'
        '[surrogate]\nname = "pinn"\noptions = { model = "mine/b1-pinn.json" }\n'
    )
    resolved = _resolved(["run", "--config", str(cfg), "--surrogate", "picnn"])
    assert resolved["surrogate"][0] == "picnn" and resolved["surrogate"][1]["model"] is None
    same = _resolved(["run", "--config", str(cfg), "--surrogate", "pinn"])
    assert same["surrogate"][1]["model"] == "mine/b1-pinn.json"


def test_list_plugins_combinations_lists_only_what_the_assembler_accepts():
    """The listing is `compatible_combinations` (the assembler's rule: capability tags and components'
    refusals, so b3 with direct-dae is not listed; test_matrix.py builds every listed one on a short
    horizon); a surrogate with no model for a plant is listed as unavailable, saying how to get one."""
    from surrogate_nmpc.assembly import check_compatible, compatible_combinations
    from surrogate_nmpc.plugins import load_registry
    from surrogate_nmpc.surrogates.neural import shipped_model

    registry = load_registry()
    proc = run_cli("list-plugins", "--combinations", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    listed = {
        tuple(r[k] for k in ("plant", "surrogate", "embedding", "backend", "transcriber")) for r in rows
    }
    assert listed == set(compatible_combinations(registry))
    assert not [r for r in rows if r["plant"] == "b3" and r["transcriber"] == "direct-dae"]
    for row in rows:
        classes = {k: registry.get(k, row[k]).cls for k in registry.components if row.get(k)}
        check_compatible(registry, classes)  # what build checks first: no refusal
        if (
            row["surrogate"] in ("pinn", "picnn")
            and not shipped_model(row["plant"], row["surrogate"]).is_file()
        ):
            assert not row["available"]
            assert f"no shipped {row['surrogate']} model for {row['plant']} (train one with" in row["reason"]
    b3_pinn = [r for r in rows if r["plant"] == "b3" and r["surrogate"] == "pinn"]
    assert b3_pinn and not any(r["available"] for r in b3_pinn)
    assert any(r["available"] for r in rows if r["plant"] == "b1" and r["surrogate"] == "pinn")


def test_every_subcommand_help_has_a_line_per_argument_and_an_example_that_parses(capsys):
    import argparse
    import shlex

    from surrogate_nmpc.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert {"list-plugins", "check-plugin", "run", "bench", "report", "train"} <= set(sub.choices)
    for name, command in sub.choices.items():
        undocumented = [a.dest for a in command._actions if not a.help]
        assert not undocumented, (name, undocumented)
        text = command.format_help()
        for action in command._actions:
            assert (action.option_strings[-1] if action.option_strings else action.dest) in text
        example = command.epilog.split("example:", 1)[1].strip()
        words = shlex.split(example)
        assert words[:2] == ["surrogate-nmpc", name], example
        parser.parse_args(words[1:])  # exits (SystemExit) on a bad example


def test_list_plugins_options_shows_defaults_and_descriptions():
    proc = run_cli("list-plugins", "--options", "casadi-ipopt")
    assert proc.returncode == 0, proc.stderr
    tol = next(line for line in proc.stdout.splitlines() if line.split()[:1] == ["tol"])
    assert "1e-08" in tol and "Ipopt `tol`" in tol
    rows = json.loads(run_cli("list-plugins", "--options", "b1", "--json").stdout)
    (b1,) = rows
    options = {o["option"]: o for o in b1["options"]}
    assert b1["kind"] == "plant" and options["prediction_horizon"]["default"] == 40
    assert options["k"]["description"] == "second-order rate constant"
    missing = run_cli("list-plugins", "--options", "no-such")
    assert missing.returncode == 2 and "no component is named 'no-such'" in missing.stderr


def test_plain_progress_logs_a_few_lines_and_routes_warnings(capsys):
    import io
    import logging
    import warnings

    from surrogate_nmpc.progress import PlainProgress, configure_logging, progress_bar

    configure_logging(0)
    assert isinstance(progress_bar(total=3, file=io.StringIO()), PlainProgress)  # not a terminal
    capsys.readouterr()
    bar = progress_bar(range(1000), desc="train b1 pinn", unit="epoch")
    for _ in bar:
        bar.set_postfix_str("loss 1e-3")
    bar.close()
    with warnings.catch_warnings():  # pytest records warnings itself: route them as the CLI does
        warnings.simplefilter("always")
        logging.captureWarnings(False)  # an earlier test's capture was undone by pytest's own
        logging.captureWarnings(True)
        warnings.warn("a library warning", UserWarning, stacklevel=1)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert "\r" not in err and lines[0] == "train b1 pinn: started (1000 epochs)"
    assert sum("train b1 pinn: " in line for line in lines) <= 12
    assert any(line.startswith("train b1 pinn: 1000/1000 epochs") and line.endswith("done") for line in lines)
    assert "UserWarning: a library warning" in err
    configure_logging(-1)
    progress_bar(total=5, desc="quiet").close()
    assert capsys.readouterr().err == ""
    configure_logging(0)
