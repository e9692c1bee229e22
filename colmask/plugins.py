"""The plugin manager and the component registry behind it.

Built-in components are default plugins registered through the same hooks as
third-party ones (llm's ``DEFAULT_PLUGINS``). Third-party plugins come from
the ``colmask`` entry-point group; ``COLMASK_LOAD_PLUGINS=a,b`` loads only
those distributions (empty = none), and none load under pytest unless that
variable says so. Everything loads on first use, never at ``import colmask``.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import json
import os
import re
import sys
import types
import typing
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pluggy

from colmask import hookspecs
from colmask.errors import ColmaskError, UnknownComponentError
from colmask.interfaces import KINDS, Component

DEFAULT_PLUGINS = (
    "colmask.masks.segmenters.builtin",
    "colmask.masks.matchers",
    "colmask.dense.patchmatch.backend",
    "colmask.dense.depth_filters",
    "colmask.dense.external",
)

#: names that the plugin packages in a colmask checkout's plugins/ provide, with the package
PLUGIN_PACKAGES = {
    "geometry-sam2": "colmask-sam2",
    "manual-sam2": "colmask-sam2",
    "yolo-box-ultralytics": "colmask-yolo",  # the core yolo-box runs .pt weights through it
    "text-prompt": "colmask-text",
    "lightglue": "colmask-lightglue",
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
                if not dataclasses.is_dataclass(cls.Options):
                    raise TypeError(f"plugin {_plugin!r}: {cls.__name__}.Options is not a "
                                    "dataclass (docs/writing-plugins.md)")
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
    raise UnknownComponentError(
        f"unknown {kind.replace('_', ' ')} {name!r}; installed: {valid}{install_hint(name)}")


def install_hint(name: str) -> str:
    """How to install the plugin that provides ``name``, or ``""``."""
    if name not in PLUGIN_PACKAGES:
        return ""
    return (f" (install it with: pip install ./plugins/{PLUGIN_PACKAGES[name]}, from a colmask "
            "checkout; see docs/plugins.md)")


# --- options: one creation path for every kind ----------------------------------------------


@dataclass(frozen=True)
class OptionInfo:
    """One declared option of a component: what ``colmask plugins NAME`` prints."""

    name: str
    type: str
    default: Any
    help: str
    unit: str


def _hints(options_cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(options_cls)
    except Exception:  # an annotation that does not resolve: fall back to no conversion
        return {f.name: Any for f in dataclasses.fields(options_cls)}


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _type_name(hint: Any) -> str:
    if isinstance(hint, type):
        return hint.__name__
    return re.sub(r"(?:\w+\.)+(\w+)", r"\1", str(hint))  # colmask.x.Options -> Options


def options_of(cls: type[Component]) -> list[OptionInfo]:
    """The options component class ``cls`` declares, in declaration order."""
    hints = _hints(cls.Options)
    return [
        OptionInfo(f.name, _type_name(hints.get(f.name, Any)), _default(f),
                   f.metadata.get("help", ""), f.metadata.get("unit", ""))
        for f in dataclasses.fields(cls.Options)
    ]


_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _convert_one(value: Any, hint: Any) -> Any:
    """``value`` as type ``hint``; strings (from ``--option KEY=VALUE``) are parsed, other
    values (from Python, or numbers the command line already read) checked loosely."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None or (isinstance(value, str) and value.lower() == "none"
                             and type(None) in args):
            return None
        real = [a for a in args if a is not type(None)]
        if len(real) == 1:
            return _convert_one(value, real[0])
        for arg in real:  # a value already of one of the types stays as it is
            if isinstance(arg, type) and isinstance(value, typing.get_origin(arg) or arg):
                return value
        return value  # several types, e.g. "person,car" or 0: the component parses it
    if hint is Any or hint is None:
        return value
    target = origin or hint
    if target is bool:
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in _TRUE or text in _FALSE:
            return text in _TRUE
        raise ValueError(f"{value!r} is not a boolean (true/false)")
    if target is int:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ValueError(f"{value!r} is not an integer")
        return int(value)
    if target is float:
        if isinstance(value, bool):
            raise ValueError(f"{value!r} is not a number")
        return float(value)
    if target is str:
        return value if isinstance(value, str) else str(value)
    if isinstance(target, type) and issubclass(target, Path):
        return Path(value).expanduser()
    if target in (dict, list, tuple):
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                if target is dict:
                    raise ValueError(f"{value!r} is not a JSON object") from None
                value = value.split()  # a list of words: extra_args="--a 1 --b"
        if target is dict and not isinstance(value, dict):
            raise ValueError(f"{value!r} is not a JSON object")
        if target is not dict and not isinstance(value, (list, tuple)):
            raise ValueError(f"{value!r} is not a JSON list")
        items = [a for a in typing.get_args(hint) if a is not Ellipsis]
        if target is not dict and items:  # tuple[float, float]: each item converted
            value = [_convert_one(v, items[min(i, len(items) - 1)]) for i, v in enumerate(value)]
        return target(value)
    return value


def build_options(options_cls: type, raw: dict[str, Any], owner: str, base: Any = None) -> Any:
    """An ``options_cls`` instance from ``raw`` (strings from ``--option KEY=VALUE`` or
    Python values), on top of ``base`` (an instance; default: the class's defaults); an
    unknown key or a bad value is one ColmaskError naming ``owner``, the option and the
    valid ones."""
    fields = {f.name: f for f in dataclasses.fields(options_cls)}
    hints = _hints(options_cls)
    given = {str(k).replace("-", "_"): v for k, v in raw.items()}
    unknown = sorted(set(given) - set(fields))
    if unknown:
        valid = ", ".join(fields) or "none"
        raise ColmaskError(
            f"{owner} does not take option(s) {', '.join(unknown)}; it takes: {valid} "
            "(colmask plugins NAME lists them with their defaults)"
        )
    values = {}
    for key, value in given.items():
        try:
            values[key] = _convert_one(value, hints.get(key, Any))
        except (TypeError, ValueError) as exc:
            raise ColmaskError(f"{owner} option {key}: {exc}") from None
    try:
        return options_cls(**values) if base is None else dataclasses.replace(base, **values)
    except (TypeError, ValueError) as exc:
        raise ColmaskError(f"{owner}: {exc}") from None


def component_label(kind: str, name: str) -> str:
    return f"{kind.replace('_', ' ')} {name!r}"


def create(kind: str, name: str, **options: Any) -> Component:
    """The registered ``kind`` component ``name`` built with ``options``: the one creation
    path for every kind. Strings are converted to each declared option's type; an unknown
    option or a bad value is a ColmaskError naming the component and the option."""
    cls = get(kind, name)
    label = component_label(kind, name)
    built = build_options(cls.Options, options, label)
    try:
        return cls(built)
    except TypeError as exc:  # a component whose __init__ breaks the rule
        raise ColmaskError(f"{label} cannot be built from its options: {exc}") from None


def takes(kind: str, name: str, option: str) -> bool:
    """Whether component ``name`` declares ``option``."""
    return any(f.name == option for f in dataclasses.fields(get(kind, name).Options))


def find(name: str) -> list[Registered]:
    """Every registered component called ``name``, of any kind."""
    return [reg[name] for reg in registry().values() if name in reg]
