"""The import graph of the library: every module imports only its own layer or lower ones (function-level
imports included), and no module imports itself through others (neither at import time nor later)."""

import ast
from pathlib import Path

import pytest

PACKAGE = "surrogate_nmpc"
SOURCE = Path(__file__).resolve().parents[1] / "src" / PACKAGE

#: lowest first; a module belongs to the longest prefix named here;
#: "" is the package's `__init__` alone, so a module named nowhere here belongs to no layer
LAYERS = (
    (
        "errors",
        "status",
        "version",
        "physics",
        "numerics",
        "interrupts",
        "output_lock",
        "paths",
        "process",
        "progress",
        "memory",
        "user_files",
        "safe_writes",
    ),
    ("interfaces", "hookspecs", "records"),
    # the networks apart from training and embedding: description, readers, writers, evaluators
    ("networks",),
    ("plants", "surrogates"),
    ("backends",),
    ("embeddings", "transcribers"),
    ("config", "registry", "plugins", "assembly", "sizes", "controller"),
    # "": the package itself (its public API); plant_api re-exports what a plant plugin imports
    ("", "__main__", "plant_api", "cli", "bench", "plots", "testing"),
)
RANK = {prefix: rank for rank, prefixes in enumerate(LAYERS) for prefix in prefixes}


def _module_name(path: Path) -> str:
    parts = path.relative_to(SOURCE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(SOURCE.rglob("*.py"))}


def rank(module: str) -> int:
    inner = module.split(".")[1:]
    # the empty prefix is the package itself, not a layer every unlisted module falls into
    for n in range(len(inner), 0 if inner else -1, -1):
        prefix = ".".join(inner[:n])
        if prefix in RANK:
            return RANK[prefix]
    raise AssertionError(f"{module} belongs to no layer of LAYERS")


def _imported(module: str, node, modules: dict[str, Path]) -> list[str]:
    """The library modules an import statement names (a `from package import name` names the submodule
    where there is one)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == PACKAGE]
    if node.level:
        base = module.split(".") if modules[module].name == "__init__.py" else module.split(".")[:-1]
        base = base[: len(base) - node.level + 1]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if target.split(".")[0] != PACKAGE:
        return []
    return [f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target for a in node.names]


def _top_level(body):
    """The statements run at import time: the module's own, and those under its if/try blocks."""
    for node in body:
        yield node
        if isinstance(node, (ast.If, ast.Try)):
            for block in (
                node.body,
                node.orelse,
                getattr(node, "finalbody", []),
                *(h.body for h in getattr(node, "handlers", [])),
            ):
                yield from _top_level(block)


def imports(module_level: bool, modules: dict[str, Path] = MODULES) -> dict[str, set[str]]:
    graph = {}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        nodes = _top_level(tree.body) if module_level else ast.walk(tree)
        graph[module] = {
            t
            for node in nodes
            if isinstance(node, (ast.Import, ast.ImportFrom))
            for t in _imported(module, node, modules)
        }
    return graph


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return [
        f"{m} ({rank(m)}) imports {t} ({rank(t)})"
        for m, targets in graph.items()
        for t in sorted(targets)
        if rank(t) > rank(m)
    ]


def test_every_module_has_a_layer():
    assert len(MODULES) > 50
    for module in MODULES:
        rank(module)


def test_a_module_named_in_no_layer_fails():
    with pytest.raises(AssertionError, match="belongs to no layer"):
        rank(f"{PACKAGE}.unlisted_module")
    assert rank(PACKAGE) == RANK[""]


def test_no_module_imports_a_higher_layer():
    assert upward_imports(imports(module_level=False)) == []


def test_a_planted_upward_import_is_found(tmp_path):
    """The check itself can fail: a copy of two modules where the lowest one imports the controller
    inside a function."""
    package = tmp_path / PACKAGE
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "controller.py").write_text("class ClosedLoop: ...\n")
    (package / "errors.py").write_text(
        "def f():\n    from .controller import ClosedLoop\n    return ClosedLoop\n"
    )
    modules = {
        ".".join([PACKAGE, *p.relative_to(package).with_suffix("").parts]).removesuffix(".__init__"): p
        for p in package.glob("*.py")
    }
    found = upward_imports(imports(module_level=False, modules=modules))
    assert found == [
        f"{PACKAGE}.errors ({RANK['errors']}) imports {PACKAGE}.controller ({RANK['controller']})"
    ]


@pytest.mark.parametrize("low", ["interfaces", "physics", "numerics"])
def test_the_interfaces_physics_and_numerics_import_no_implementation(low):
    implementations = (
        "plants",
        "networks",
        "surrogates",
        "embeddings",
        "backends",
        "transcribers",
        "bench",
        "cli",
    )
    graph = imports(module_level=False)
    found = [
        f"{m} imports {t}"
        for m, targets in graph.items()
        if m.split(".")[1:2] == [low]
        for t in sorted(targets)
        if set(t.split(".")[1:2]) & set(implementations)
    ]
    assert found == []


@pytest.mark.parametrize("module_level", [True, False], ids=["module-level imports", "all imports"])
def test_imports_have_no_circle(module_level):
    graph = imports(module_level)
    state: dict[str, str] = {}
    circles = []

    def visit(module, path):
        state[module] = "open"
        for target in sorted(graph.get(module, ())):
            if state.get(target) == "open":
                circles.append(" -> ".join([*path[path.index(target) :], target]))
            elif target not in state:
                visit(target, [*path, target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert circles == []
