"""The worked examples in `examples/` stay in step with the library: their bench matrix parses and
passes the bench's checks, and their scripts compile. Nothing is trained or solved here."""

import py_compile
from pathlib import Path

from surrogate_nmpc.bench.matrix import expand, load_matrix
from surrogate_nmpc.bench.runner import preflight

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_the_bring_your_own_network_matrix_is_a_bench_matrix(registry):
    cases = expand(load_matrix(str(EXAMPLES / "user-b1.toml")), registry)
    assert {(c.approach, c.backend) for c in cases} == {
        ("direct transcription", "casadi-ipopt"),
        ("EFE", "casadi-ipopt"),
        ("EFE", "pyomo-cyipopt"),
        ("ECE-FS", "pyomo-cyipopt"),
        ("ECE-RS", "pyomo-cyipopt"),
        ("shooting", "scipy-slsqp"),
    }
    assert [c.id for c in cases if c.baseline] == ["b1-mechanistic-casadi-ipopt"]
    script = (EXAMPLES / "bring_your_own_network.py").read_text(encoding="utf-8")
    assert '"examples/user-b1.onnx"' in script  # the file the script writes by default
    for case in cases:
        surrogate = case.experiment.get("surrogate")
        if surrogate is not None:
            assert surrogate == {"name": "onnx", "options": {"model": "examples/user-b1.onnx"}}
        steps, unavailable = preflight(case, registry)  # options checked, nothing built
        assert steps == 100 or unavailable, (case.id, unavailable)


def test_the_example_scripts_compile(tmp_path):
    for script in EXAMPLES.glob("*.py"):
        py_compile.compile(str(script), cfile=str(tmp_path / f"{script.stem}.pyc"), doraise=True)
