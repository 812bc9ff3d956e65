"""The worked examples in `examples/` stay in step with the library: their bench matrix parses and
passes the bench's checks, and their scripts compile. Nothing is trained or solved here."""

import importlib
import py_compile
import textwrap
from pathlib import Path

import numpy as np
import pytest

from surrogate_nmpc.bench.matrix import expand, load_matrix
from surrogate_nmpc.bench.runner import preflight
from surrogate_nmpc.physics.ops import NUMPY_OPS
from surrogate_nmpc.status import CaseState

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
            # written "user-b1.onnx": a relative model path is read from the matrix file's folder
            assert surrogate == {"name": "onnx", "options": {"model": str(EXAMPLES / "user-b1.onnx")}}
        plan = preflight(case, registry)  # options checked, nothing built
        assert plan.steps == 100 or plan.state is CaseState.UNAVAILABLE, (case.id, plan)


def test_the_example_scripts_compile(tmp_path):
    for script in EXAMPLES.glob("*.py"):
        py_compile.compile(str(script), cfile=str(tmp_path / f"{script.stem}.pyc"), doraise=True)


DOCS = EXAMPLES.parent / "docs"
QUOTED = "<!-- quoted from examples/counterflow_plant.py -->\n```python\n"


def test_the_blocks_the_plugin_guide_quotes_are_the_counterflow_example():
    """docs/writing-plugins.md walks through examples/counterflow_plant.py by quoting it: each quoted block
    is consecutive lines of the file as it stands (methods dedented and blank lines as `ruff format` writes
    them in a Markdown block)."""
    guide = (DOCS / "writing-plugins.md").read_text(encoding="utf-8")
    source = (EXAMPLES / "counterflow_plant.py").read_text(encoding="utf-8")
    lines = [line for line in source.splitlines() if line.strip()]
    blocks = [part.split("\n```", 1)[0] for part in guide.split(QUOTED)[1:]]
    assert len(blocks) >= 6
    for block in blocks:
        quoted = textwrap.dedent("\n".join(line for line in block.splitlines() if line.strip()))
        n = quoted.count("\n") + 1
        pieces = {textwrap.dedent("\n".join(lines[i : i + n])) for i in range(len(lines) - n + 1)}
        assert quoted in pieces, block


def test_the_counterflow_example_registers_as_a_plugin_module():
    import counterflow_plant  # examples/ is on pytest's pythonpath

    from surrogate_nmpc.plugins import load_registry

    registry = load_registry(extra_plugins=[counterflow_plant], autoload=False)
    plant = registry.get("plant", "hx-counterflow").cls()
    x = plant.initial_state()
    np.testing.assert_allclose(plant.rhs(x, plant.initial_input(), NUMPY_OPS), 0, atol=1e-9)
    assert x[0, 0] > x[0, -1] and x[1, -1] < x[1, 0]  # hot cools toward +z, cold warms toward -z


@pytest.mark.parametrize(
    "path", ["plugins/cstr-cascade/src/surrogate_nmpc_cstr/plugin.py", "examples/counterflow_plant.py"]
)
def test_the_plant_examples_import_the_library_through_plant_api_only(path):
    """What a plant plugin needs is in `surrogate_nmpc.plant_api`; every name there is the object at its deep
    path, which keeps working."""
    import ast

    import surrogate_nmpc.plant_api as api

    tree = ast.parse((EXAMPLES.parent / path).read_text(encoding="utf-8"))
    modules = {
        n.module
        for n in ast.walk(tree)
        if isinstance(n, ast.ImportFrom) and n.module.startswith("surrogate_nmpc")
    }
    assert modules == {"surrogate_nmpc.plant_api"}
    deep = {
        "surrogate_nmpc.errors": ["PlantSimulationError"],
        "surrogate_nmpc.hookspecs": ["hookimpl"],
        "surrogate_nmpc.interfaces.component": ["modules_available"],
        "surrogate_nmpc.interfaces.plant": ["Plant", "PlantConfig", "setpoint_schedule"],
        "surrogate_nmpc.physics.ops": ["NUMPY_OPS", "ArrayOps", "ops_for", "ops_named"],
        "surrogate_nmpc.physics.transport": ["upwind_difference"],
        "surrogate_nmpc.plants.grid": ["SteadyStartPlant"],
        "surrogate_nmpc.plants.simulation": ["BackwardEulerPlant", "MethodOfLinesPlant"],
    }
    assert sorted(n for names in deep.values() for n in names) == sorted(api.__all__)
    for module, names in deep.items():
        for name in names:
            assert getattr(importlib.import_module(module), name) is getattr(api, name), name
