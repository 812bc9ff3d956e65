"""The package works where a POSIX-only module is missing (Windows has no `resource`): it is imported
where it is used, behind `memory`, and the figure it gives is then left unset."""

import json
import subprocess
import sys
import textwrap

WITHOUT_RESOURCE = "import sys; sys.modules['resource'] = None  # `import resource` raises ImportError\n"


def run_without_resource(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", WITHOUT_RESOURCE + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
    )


def test_the_package_and_its_command_import_without_the_resource_module(tmp_path):
    proc = run_without_resource(
        """
        import surrogate_nmpc
        from surrogate_nmpc.cli import main
        from surrogate_nmpc.memory import peak_rss_mb

        assert peak_rss_mb() is None
        assert main(["list-plugins", "--json"]) == 0
        """,
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert {"kind": "plant", "name": "b1"}.items() <= json.loads(proc.stdout)[0].items()


def test_a_closed_loop_runs_and_records_without_the_resource_module(tmp_path):
    proc = run_without_resource(
        """
        import surrogate_nmpc

        summary = surrogate_nmpc.run({"plant": "b1", "steps": 1}, "run")
        assert summary["completed"] == "completed" and summary["n_steps"] == 1
        """,
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["peak_rss_mb"] is None and summary["n_steps"] == 1  # unknown here, not a made-up 0
