"""Loading plugins: the built-in modules first, then third-party entry points (group `surrogate_nmpc`)."""

from __future__ import annotations

import difflib
import importlib
import os
import sys
from importlib.metadata import entry_points

import pluggy

from . import hookspecs
from .errors import PluginRegistrationError
from .hookspecs import HOOKS, PROJECT
from .interfaces import KINDS
from .registry import PluginFailure, Registry

#: built-in plugin modules, each with `surrogate_nmpc_register_*` hook implementations
DEFAULT_PLUGINS = tuple(f"surrogate_nmpc.{kind}s.builtin" for kind in KINDS)

DISABLE_AUTOLOAD_ENV = "SURROGATE_NMPC_DISABLE_PLUGIN_AUTOLOAD"


def _autoload_disabled() -> bool:
    return os.environ.get(DISABLE_AUTOLOAD_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _first_line(text: str) -> str:
    return next((line.strip() for line in text.splitlines() if line.strip()), "")


def _run_plugin_code(fn):
    """`(fn(), None)`, or `(None, one-line reason)` for any exception, `SystemExit` included: a plugin must
    not end the command. Ctrl-C (`KeyboardInterrupt`) still interrupts."""
    try:
        return fn(), None
    except KeyboardInterrupt:
        raise
    except BaseException as exc:
        message = _first_line(str(exc))
        return None, f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def plugin_manager(
    extra_plugins=(), autoload: bool | None = None
) -> tuple[pluggy.PluginManager, dict[str, str], list[PluginFailure]]:
    """A plugin manager with the built-ins, entry points (unless disabled) and `extra_plugins` registered.

    Returns it with the origin of each registered plugin name and the plugins that failed to load.
    """
    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(hookspecs)
    origins: dict[str, str] = {}
    failures: list[PluginFailure] = []
    for module_name in DEFAULT_PLUGINS:
        pm.register(importlib.import_module(module_name), name=module_name)
        origins[module_name] = "builtin"
    if autoload is None:
        autoload = not _autoload_disabled()
    if autoload:
        for ep in entry_points(group=PROJECT):
            origin = f"{ep.dist.name} {ep.dist.version}" if ep.dist else ep.value
            if pm.has_plugin(ep.name) or pm.is_blocked(ep.name):
                continue
            _, error = _run_plugin_code(lambda: pm.register(ep.load(), name=ep.name))
            if error:
                failures.append(PluginFailure(ep.name, origin, error))
                continue
            origins[ep.name] = origin
    for plugin in extra_plugins:
        name = pm.register(plugin)
        origins[name] = getattr(plugin, "__name__", name)
    return pm, origins, failures


def _unknown_hooks(pm: pluggy.PluginManager, origins: dict[str, str]) -> list[PluginFailure]:
    """What pluggy's `check_pending` raises at the first of: hook implementations without a hook spec (typos)."""
    warnings = []
    for hook_name, caller in vars(pm.hook).items():
        if hook_name.startswith("_") or caller.has_spec():
            continue
        close = difflib.get_close_matches(hook_name, HOOKS.values(), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        for impl in caller.get_hookimpls():
            if not impl.optionalhook:
                origin = origins.get(impl.plugin_name, impl.plugin_name)
                warnings.append(
                    PluginFailure(impl.plugin_name, origin, f"unknown hook {hook_name!r} ignored{hint}")
                )
    return warnings


#: the registries of the installed plugins built so far, by (autoload, the import path they were found on)
_LOADED: dict[tuple[bool, tuple[str, ...]], Registry] = {}


def load_registry(extra_plugins=(), autoload: bool | None = None, *, refresh: bool = False) -> Registry:
    """Collect every component class that the registered plugins provide.

    A hook that fails, or a class that `Registry.add` refuses (name taken, no NAME or Config, not a
    component), becomes a failure of its plugin and loading carries on: a broken plugin must not
    stop the commands that do not need it, and of two classes with one name the first one stays.

    Without `extra_plugins` the registry is built once per process, the first time it is asked for,
    and again only where the import path or the autoload setting changed since, or with `refresh`
    (after installing a plugin into the running process, say).
    """
    if autoload is None:
        autoload = not _autoload_disabled()
    if extra_plugins:
        return _build_registry(extra_plugins, autoload)
    key = (autoload, tuple(sys.path))
    if refresh or key not in _LOADED:
        _LOADED[key] = _build_registry((), autoload)
    return _LOADED[key]


def _build_registry(extra_plugins, autoload: bool) -> Registry:
    pm, origins, failures = plugin_manager(extra_plugins, autoload)
    registry = Registry(failures=failures, warnings=_unknown_hooks(pm, origins))
    for kind, hook_name in HOOKS.items():
        for impl in getattr(pm.hook, hook_name).get_hookimpls():
            origin = origins.get(impl.plugin_name, impl.plugin_name)
            classes, error = _run_plugin_code(impl.function)
            if error:
                error = f"{hook_name} raised {error}"
            elif not isinstance(classes, (list, tuple, type(None))):
                error = f"{hook_name} returned {_first_line(repr(classes))}, not a list of classes"
            if error:
                registry.failures.append(PluginFailure(impl.plugin_name, origin, error))
                continue
            for cls in classes or ():
                try:
                    registry.add(kind, cls, origin)
                except PluginRegistrationError as exc:
                    registry.failures.append(PluginFailure(impl.plugin_name, origin, str(exc)))
    return registry
