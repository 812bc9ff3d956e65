"""Plugin loading: built-ins, entry points, broken plugins, duplicates, autoload switch, listings."""

import json
import sys
import types

import pytest
from conftest import assert_loads_no_heavy_library, fake_distribution
from test_cli import run_cli

from surrogate_nmpc import hookimpl
from surrogate_nmpc.cli import main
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


def test_a_clashing_name_keeps_the_first_class_and_lists_the_second():
    class Impostor(IsothermalPFRPlant):
        pass

    registry = load_registry(
        extra_plugins=[_plugin(surrogate_nmpc_register_plants=lambda: [Impostor])], autoload=False
    )
    assert registry.get("plant", "b1").cls is IsothermalPFRPlant
    [failure] = registry.failures
    assert failure.name == "test_plugin" and "'b1'" in failure.error
    assert "IsothermalPFRPlant" in failure.error and "Impostor" in failure.error


class _NoName(IsothermalPFRPlant):
    NAME = ""


class _NoConfig(IsothermalPFRPlant):
    NAME = "no-config"
    Config = None


class _Fine(IsothermalPFRPlant):
    NAME = "fine"


@pytest.mark.parametrize(
    "returned, reason",
    [
        ([dict, _Fine], "not a Plant subclass"),
        ([_NoName, _Fine], "without a NAME"),
        ([_NoConfig, _Fine], "without a Config"),
        (_Fine, "not a list of classes"),
    ],
)
def test_a_hook_returning_a_non_component_is_listed_and_the_rest_registered(returned, reason):
    registry = load_registry(
        extra_plugins=[_plugin(surrogate_nmpc_register_plants=lambda: returned)], autoload=False
    )
    [failure] = registry.failures
    assert failure.name == "test_plugin" and reason in failure.error and "\n" not in failure.error
    assert "b1" in registry.names("plant")
    assert ("fine" in registry.names("plant")) == isinstance(returned, list)
    assert "no-config" not in registry.names("plant")


def test_a_hook_calling_sys_exit_is_listed_not_the_end():
    def surrogate_nmpc_register_plants():
        sys.exit("plugin says no")

    registry = load_registry(
        extra_plugins=[_plugin(surrogate_nmpc_register_plants=surrogate_nmpc_register_plants)], autoload=False
    )
    [failure] = registry.failures
    assert failure.error == "surrogate_nmpc_register_plants raised SystemExit: plugin says no"
    assert "b1" in registry.names("plant")


def test_ctrl_c_inside_a_plugin_still_interrupts():
    def surrogate_nmpc_register_plants():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        load_registry(
            extra_plugins=[_plugin(surrogate_nmpc_register_plants=surrogate_nmpc_register_plants)],
            autoload=False,
        )


def test_an_unknown_hook_name_is_a_warning_and_the_known_ones_still_count():
    plugin = _plugin(
        surrogate_nmpc_register_plant=lambda: [_Fine], surrogate_nmpc_register_plants=lambda: [_Fine]
    )
    registry = load_registry(extra_plugins=[plugin], autoload=False)
    assert not registry.failures and "fine" in registry.names("plant")
    [warning] = registry.warnings
    assert warning.name == "test_plugin"
    assert (
        warning.error
        == "unknown hook 'surrogate_nmpc_register_plant' ignored; did you mean 'surrogate_nmpc_register_plants'?"
    )


def _broken_plugins(tmp_path):
    """A folder with three installed plugins: one clashing with b1, one exiting at import, one with a misnamed hook."""
    site = tmp_path / "site"
    site.mkdir()
    fake_distribution(
        site,
        "clashing",
        "clashing_plugin",
        (
            "from surrogate_nmpc import hookimpl\n"
            "from surrogate_nmpc.plants.pfr import IsothermalPFRPlant\n"
            "class Impostor(IsothermalPFRPlant):\n    pass\n"
            "@hookimpl\ndef surrogate_nmpc_register_plants():\n    return [Impostor]\n"
        ),
    )
    fake_distribution(site, "exiting", "exiting_plugin", "import sys\nsys.exit('no thanks')\n")
    fake_distribution(
        site,
        "misnamed",
        "misnamed_plugin",
        (
            "from surrogate_nmpc import hookimpl\n"
            "@hookimpl\ndef surrogate_nmpc_register_plant():\n    return []\n"
        ),
    )
    return site


def test_list_plugins_lists_clashing_exiting_and_misnamed_plugins(tmp_path):
    proc = run_cli("list-plugins", "--json", pythonpath=_broken_plugins(tmp_path))
    assert proc.returncode == 0, proc.stderr
    rows = {(r["kind"], r["name"]): r for r in json.loads(proc.stdout)}
    assert rows[("plant", "b1")]["origin"] == "builtin"
    assert rows[("plant", "cstr-cascade")]["available"] is True
    clashing, exiting, misnamed = (
        rows[("plugin", "clashing")],
        rows[("plugin", "exiting")],
        rows[("plugin", "misnamed")],
    )
    assert clashing["origin"] == "clashing 9.9" and not clashing["available"]
    assert (
        clashing["reason"].startswith("broken: two plants are named 'b1'")
        and "clashing_plugin.Impostor" in clashing["reason"]
    )
    assert not exiting["available"] and exiting["reason"] == "broken: SystemExit: no thanks"
    assert misnamed["available"] and misnamed["reason"].startswith(
        "warning: unknown hook 'surrogate_nmpc_register_plant'"
    )


def test_run_works_beside_clashing_and_exiting_plugins(tmp_path):
    out = tmp_path / "out"
    proc = run_cli(
        "run", "b1", "--steps", "2", "--out", str(out), "--quiet", pythonpath=_broken_plugins(tmp_path)
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_steps"] == 2 and summary["config"]["plant"]["origin"] == "builtin"


def test_broken_plugin_is_listed_and_does_not_break_the_others(tmp_path, monkeypatch):
    fake_distribution(tmp_path, "broken_plugin", "module_that_does_not_exist_anywhere")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry = load_registry()
    failure = [f for f in registry.failures if f.name == "broken_plugin"]
    assert failure and failure[0].origin == "broken_plugin 9.9"
    assert "ModuleNotFoundError" in failure[0].error
    assert "b1" in registry.names("plant") and "cstr-cascade" in registry.names("plant")


def test_the_installed_plugins_are_loaded_once_until_the_path_changes_or_a_refresh(tmp_path, monkeypatch):
    first = load_registry()
    assert load_registry() is first  # one CLI command asks several times
    assert load_registry(refresh=True) is not first
    fake_distribution(tmp_path, "late_plugin", "module_that_does_not_exist_anywhere")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "late_plugin" in [f.name for f in load_registry().failures]  # a new path is searched again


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
    assert_loads_no_heavy_library("from surrogate_nmpc.cli import main; main(['list-plugins'])")


def test_unavailable_component_is_listed_with_its_reason(capsys):
    from surrogate_nmpc.interfaces.component import modules_available

    class NeedsMissing(IsothermalPFRPlant):
        NAME = "needs-missing"

        @classmethod
        def available(cls):
            return modules_available("no_such_module_xyz", hint="pip install no-such-module")

    registry = load_registry(
        extra_plugins=[_plugin(surrogate_nmpc_register_plants=lambda: [NeedsMissing])], autoload=False
    )
    availability = registry.get("plant", "needs-missing").availability()
    assert not availability and availability.reason == "needs no_such_module_xyz: pip install no-such-module"
