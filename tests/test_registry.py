"""Plugin loading: built-ins, entry points, broken plugins, duplicates, autoload switch, listings."""

import json
import subprocess
import sys
import types

import pytest

from surrogate_nmpc import hookimpl
from surrogate_nmpc.cli import main
from surrogate_nmpc.errors import PluginRegistrationError
from surrogate_nmpc.hookspecs import HOOKS
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
from surrogate_nmpc.plugins import DISABLE_AUTOLOAD_ENV, load_registry


def _plugin(**hooks):
    module = types.ModuleType("test_plugin")
    for name, fn in hooks.items():
        setattr(module, name, hookimpl(fn))
    return module


def test_builtins_cover_every_hook(registry):
    for kind in HOOKS:
        assert any(e.origin == "builtin" for e in registry.components[kind].values()), kind
    assert {"b1", "b2"} <= set(registry.names("plant"))
    assert {"pinn", "picnn"} <= set(registry.names("surrogate"))


def test_duplicate_names_are_rejected_with_both_classes():
    class Impostor(IsothermalPFRPlant):
        pass

    plugin = _plugin(surrogate_nmpc_register_plants=lambda: [Impostor])
    with pytest.raises(PluginRegistrationError) as err:
        load_registry(extra_plugins=[plugin], autoload=False)
    message = str(err.value)
    assert "'b1'" in message and "IsothermalPFRPlant" in message and "Impostor" in message


def test_hook_returning_a_non_component_is_rejected():
    plugin = _plugin(surrogate_nmpc_register_plants=lambda: [dict])
    with pytest.raises(PluginRegistrationError, match="not a Plant subclass"):
        load_registry(extra_plugins=[plugin], autoload=False)


def _fake_distribution(tmp_path, name, module):
    dist = tmp_path / f"{name}-9.9.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 9.9\n")
    (dist / "entry_points.txt").write_text(f"[surrogate_nmpc]\n{name} = {module}\n")


def test_broken_plugin_is_listed_and_does_not_break_the_others(tmp_path, monkeypatch):
    _fake_distribution(tmp_path, "broken_plugin", "module_that_does_not_exist_anywhere")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry = load_registry()
    failure = [f for f in registry.failures if f.name == "broken_plugin"]
    assert failure and failure[0].origin == "broken_plugin 9.9"
    assert "ModuleNotFoundError" in failure[0].error
    assert "b1" in registry.names("plant") and "cstr-cascade" in registry.names("plant")


def test_installed_distribution_shows_up_with_its_origin(registry):
    entry = registry.get("plant", "cstr-cascade")
    assert entry.origin == "surrogate-nmpc-cstr-cascade 0.1.0"


def test_autoload_can_be_disabled(monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    registry = load_registry()
    assert "cstr-cascade" not in registry.names("plant")
    assert "b1" in registry.names("plant")


def test_list_plugins_json(capsys):
    assert main(["list-plugins", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows and all(set(r) == {"kind", "name", "origin", "available", "reason"} for r in rows)
    by_name = {(r["kind"], r["name"]): r for r in rows}
    assert by_name[("backend", "casadi-ipopt")]["available"] is True
    assert by_name[("plant", "cstr-cascade")]["origin"] == "surrogate-nmpc-cstr-cascade 0.1.0"


def test_list_plugins_imports_no_heavy_library():
    code = (
        "import sys; from surrogate_nmpc.cli import main; main(['list-plugins']);"
        "heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'casadi', 'pyomo', 'omlt')];"
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_unavailable_component_is_listed_with_its_reason(capsys):
    from surrogate_nmpc.interfaces.component import modules_available

    class NeedsMissing(IsothermalPFRPlant):
        NAME = "needs-missing"

        @classmethod
        def available(cls):
            return modules_available("no_such_module_xyz", hint="pip install no-such-module")

    registry = load_registry(extra_plugins=[_plugin(surrogate_nmpc_register_plants=lambda: [NeedsMissing])], autoload=False)
    availability = registry.get("plant", "needs-missing").availability()
    assert not availability and availability.reason == "needs no_such_module_xyz: pip install no-such-module"
