"""The plugin manager and the component registry behind it.

Built-in components are default plugins registered through the same hooks as
third-party ones (llm's ``DEFAULT_PLUGINS``). Third-party plugins come from
the ``colmask`` entry-point group; ``COLMASK_LOAD_PLUGINS=a,b`` loads only
those distributions (empty = none), and none load under pytest unless that
variable says so. Everything loads on first use, never at ``import colmask``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import sys
import warnings
from dataclasses import dataclass

import pluggy

from colmask import hookspecs
from colmask.errors import UnknownComponentError
from colmask.interfaces import KINDS, Component

DEFAULT_PLUGINS = (
    "colmask.masks.segmenters.builtin",
    "colmask.masks.matchers",
    "colmask.dense.patchmatch.backend",
    "colmask.dense.depth_filters",
    "colmask.dense.external",
)

#: names that installable plugins provide, with the extra that installs them
KNOWN_EXTRAS = {
    "geometry-sam2": "sam2",
    "manual-sam2": "sam2",
    "yolo-box-ultralytics": "yolo",  # the core yolo-box runs .pt weights through it
    "text-prompt": "text",
    "lightglue": "lightglue",
}

HOOKS = {
    "segmenter": "register_segmenters",
    "matcher": "register_matchers",
    "mvs_backend": "register_mvs_backends",
    "depth_filter": "register_depth_filters",
}


@dataclass(frozen=True)
class Registered:
    """A component class and the plugin that registered it."""

    name: str
    kind: str
    cls: type[Component]
    plugin: str
    version: str


class PluginWarning(UserWarning):
    """A plugin failed to load or registered a clashing name."""


_pm: pluggy.PluginManager | None = None
_registry: dict[str, dict[str, Registered]] | None = None


def _plugin_version(plugin_name: str) -> str:
    from colmask import __version__

    if plugin_name.startswith("colmask."):
        return __version__
    try:
        return importlib.metadata.version(plugin_name)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _load_entry_points(pm: pluggy.PluginManager) -> None:
    selected = os.environ.get("COLMASK_LOAD_PLUGINS")
    if selected is None and getattr(sys, "_called_from_test", False):
        return
    wanted = None if selected is None else {s.strip() for s in selected.split(",") if s.strip()}
    for ep in importlib.metadata.entry_points(group="colmask"):
        dist = ep.dist.name if ep.dist is not None else ep.name
        if wanted is not None and dist not in wanted and ep.name not in wanted:
            continue
        try:
            module = ep.load()
        except Exception as exc:  # a broken plugin must not break colmask
            warnings.warn(
                f"plugin {ep.name!r} ({ep.value}) failed to load: {type(exc).__name__}: {exc}",
                PluginWarning,
                stacklevel=2,
            )
            continue
        if pm.is_registered(module) or pm.has_plugin(ep.name):
            continue
        pm.register(module, name=ep.name)


def get_plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager, built on first call."""
    global _pm
    if _pm is None:
        pm = pluggy.PluginManager("colmask")
        pm.add_hookspecs(hookspecs)
        for module_name in DEFAULT_PLUGINS:
            # a built-in is part of colmask: one that is absent is a broken install, and
            # skipping it would leave its components unknown, their tests passing vacuously
            module = importlib.import_module(module_name)
            pm.register(module, name=module_name)
        _load_entry_points(pm)
        _pm = pm
    return _pm


def reset() -> None:
    """Forget the plugin manager and the registry (tests; after installing a plugin)."""
    global _pm, _registry
    _pm = None
    _registry = None


def invalidate() -> None:
    """Rebuild the registry on next use, e.g. after ``pm.register`` of a test plugin."""
    global _registry
    _registry = None


def _collect() -> dict[str, dict[str, Registered]]:
    pm = get_plugin_manager()
    registry: dict[str, dict[str, Registered]] = {kind: {} for kind in KINDS}
    for kind, hook_name in HOOKS.items():
        base = KINDS[kind]
        hook = getattr(pm.hook, hook_name)
        for impl in hook.get_hookimpls():
            plugin_name = pm.get_name(impl.plugin) or repr(impl.plugin)

            def register(cls: type, _kind=kind, _base=base, _plugin=plugin_name) -> None:
                if not (isinstance(cls, type) and issubclass(cls, _base)):
                    raise TypeError(
                        f"plugin {_plugin!r} registered {cls!r} as a {_kind}, "
                        f"which is not a subclass of {_base.__name__}"
                    )
                name = getattr(cls, "name", None)
                if not isinstance(name, str) or not name:
                    raise TypeError(f"plugin {_plugin!r}: {cls.__name__} has no name")
                existing = registry[_kind].get(name)
                if existing is not None:
                    warnings.warn(
                        f"{_kind} {name!r} from plugin {_plugin!r} clashes with the one from "
                        f"{existing.plugin!r}; keeping {existing.plugin!r}",
                        PluginWarning,
                        stacklevel=2,
                    )
                    return
                registry[_kind][name] = Registered(
                    name, _kind, cls, _plugin, _plugin_version(_plugin)
                )

            try:
                impl.function(register=register)
            except Exception as exc:
                if plugin_name in DEFAULT_PLUGINS:
                    raise
                warnings.warn(
                    f"plugin {plugin_name!r} failed in {hook_name}: {type(exc).__name__}: {exc}",
                    PluginWarning,
                    stacklevel=2,
                )
    return registry


def registry() -> dict[str, dict[str, Registered]]:
    """``{kind: {name: Registered}}`` for every loaded plugin."""
    global _registry
    if _registry is None:
        _registry = _collect()
    return _registry


def names(kind: str) -> list[str]:
    return sorted(registry()[kind])


def get(kind: str, name: str) -> type[Component]:
    """The class registered as ``name``; an unknown name lists the valid ones."""
    found = registry()[kind].get(name)
    if found is not None:
        return found.cls
    valid = ", ".join(names(kind)) or "none"
    message = f"unknown {kind.replace('_', ' ')} {name!r}; installed: {valid}"
    if name in KNOWN_EXTRAS:
        extra = KNOWN_EXTRAS[name]  # the extra brings the heavy deps, plugins/ the plugin
        message += (
            f" (install it with: pip install 'colmask[{extra}]' plugins/colmask-{extra}, "
            "from a colmask checkout; see docs/plugins.md)"
        )
    raise UnknownComponentError(message)
