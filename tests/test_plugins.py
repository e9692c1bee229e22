"""Plugin discovery and the registry (tests register tiny fake plugins, as llm's do)."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import types

import numpy as np
import pytest

from colmask import hookimpl, hookspecs, plugins
from colmask.errors import UnknownComponentError
from colmask.interfaces import Segmentation, Segmenter


class FakeSegmenter(Segmenter):
    name = "fake-everything"
    description = "marks every pixel as occluder"

    def segment(self, sequence):
        for index, (w, h) in enumerate(sequence.sizes):
            yield Segmentation(index, np.ones((h, w), bool))


class FakePlugin:
    @hookimpl
    def register_segmenters(self, register):
        register(FakeSegmenter)


@pytest.fixture(autouse=True)
def fresh_registry(monkeypatch):
    monkeypatch.delenv("COLMASK_LOAD_PLUGINS", raising=False)
    plugins.reset()
    yield
    plugins.reset()


def _entry_point(name: str, value: str, dist: str):
    ep = importlib.metadata.EntryPoint(name=name, value=value, group="colmask")
    return ep._for(types.SimpleNamespace(name=dist))  # what importlib does for installed dists


def _patch_entry_points(monkeypatch, eps):
    def entry_points(group=None, **kwargs):
        return [ep for ep in eps if group in (None, ep.group)]

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)


def test_builtins_are_registered_through_the_hooks():
    reg = plugins.registry()
    assert {"none", "folder"} <= set(reg["segmenter"])
    assert reg["segmenter"]["none"].plugin == "colmask.masks.segmenters.builtin"
    assert set(reg) == {"segmenter", "matcher", "mvs_backend", "depth_filter"}


def test_register_and_unregister_a_fake_plugin():
    pm = plugins.get_plugin_manager()
    plugin = FakePlugin()
    pm.register(plugin, name="fake")
    try:
        plugins.invalidate()
        assert plugins.get("segmenter", "fake-everything") is FakeSegmenter
        assert plugins.registry()["segmenter"]["fake-everything"].plugin == "fake"
    finally:
        pm.unregister(plugin)
        plugins.invalidate()
    assert "fake-everything" not in plugins.names("segmenter")


def test_unknown_name_lists_valid_names_and_extras():
    with pytest.raises(UnknownComponentError, match="installed: .*folder.*none"):
        plugins.get("segmenter", "nope")
    with pytest.raises(UnknownComponentError, match=r"pip install 'colmask\[sam2\]'"):
        plugins.get("segmenter", "geometry-sam2")


def test_duplicate_names_are_reported():
    class Clash(FakeSegmenter):
        name = "none"

    class ClashPlugin:
        @hookimpl
        def register_segmenters(self, register):
            register(Clash)

    pm = plugins.get_plugin_manager()
    plugin = ClashPlugin()
    pm.register(plugin, name="clash")
    try:
        plugins.invalidate()
        with pytest.warns(plugins.PluginWarning, match="'none' from plugin 'clash' clashes"):
            reg = plugins.registry()
        assert reg["segmenter"]["none"].cls is not Clash
    finally:
        pm.unregister(plugin)


def test_registering_a_non_component_is_an_error_naming_the_plugin():
    class Bad:
        @hookimpl
        def register_segmenters(self, register):
            register(int)

    pm = plugins.get_plugin_manager()
    plugin = Bad()
    pm.register(plugin, name="bad-plugin")
    try:
        plugins.invalidate()
        with pytest.warns(plugins.PluginWarning, match="bad-plugin"):
            assert "none" in plugins.registry()["segmenter"]
    finally:
        pm.unregister(plugin)


def test_entry_point_plugin_is_discovered(monkeypatch):
    module = types.ModuleType("colmask_fake_ep")
    module.register_segmenters = hookimpl(lambda register: register(FakeSegmenter))
    monkeypatch.setitem(sys.modules, "colmask_fake_ep", module)
    _patch_entry_points(monkeypatch, [_entry_point("fake", "colmask_fake_ep", "colmask-fake")])
    monkeypatch.setenv("COLMASK_LOAD_PLUGINS", "colmask-fake")
    assert plugins.get("segmenter", "fake-everything") is FakeSegmenter


def test_entry_points_are_skipped_under_tests_and_with_empty_selection(monkeypatch):
    module = types.ModuleType("colmask_fake_ep")
    module.register_segmenters = hookimpl(lambda register: register(FakeSegmenter))
    monkeypatch.setitem(sys.modules, "colmask_fake_ep", module)
    _patch_entry_points(monkeypatch, [_entry_point("fake", "colmask_fake_ep", "colmask-fake")])
    assert "fake-everything" not in plugins.names("segmenter")  # sys._called_from_test
    plugins.reset()
    monkeypatch.setenv("COLMASK_LOAD_PLUGINS", "")
    assert "fake-everything" not in plugins.names("segmenter")
    plugins.reset()
    monkeypatch.setenv("COLMASK_LOAD_PLUGINS", "someone-else")
    assert "fake-everything" not in plugins.names("segmenter")


def test_broken_plugin_warns_and_colmask_keeps_working(monkeypatch):
    _patch_entry_points(
        monkeypatch, [_entry_point("broken", "colmask_no_such_module_xyz", "colmask-broken")]
    )
    monkeypatch.setenv("COLMASK_LOAD_PLUGINS", "colmask-broken")
    with pytest.warns(plugins.PluginWarning, match="'broken'.*failed to load"):
        names = plugins.names("segmenter")
    assert "none" in names


def test_import_colmask_loads_no_plugins():
    code = (
        "import sys, colmask, colmask.plugins as p; "
        "assert p._pm is None; assert 'colmask.masks.segmenters.builtin' not in sys.modules; "
        "assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_every_hook_is_documented_and_has_a_kind():
    specs = [n for n in dir(hookspecs) if n.startswith("register_")]
    assert sorted(specs) == sorted(plugins.HOOKS.values())
    for name in specs:
        assert getattr(hookspecs, name).__doc__


def test_plugins_command_lists_builtins():
    out = subprocess.run(
        [sys.executable, "-m", "colmask", "plugins"], capture_output=True, text=True, check=True
    ).stdout
    assert "segmenter" in out and "folder" in out and "colmask.masks.segmenters.builtin" in out
