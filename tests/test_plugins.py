"""Plugin discovery and the registry (tests register tiny fake plugins, as llm's do)."""

from __future__ import annotations

import importlib.metadata
import json
import subprocess
import sys
import types
from pathlib import Path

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


def test_unknown_name_lists_valid_names_and_the_plugin_package():
    with pytest.raises(UnknownComponentError, match="installed: .*folder.*none"):
        plugins.get("segmenter", "nope")
    with pytest.raises(UnknownComponentError, match=r"pip install \./plugins/colmask-sam2,"):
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


# --- one constructor rule, one creation path -------------------------------------------------


def test_every_builtin_component_declares_its_options_with_help():
    import dataclasses

    for kind, found in plugins.registry().items():
        for name, reg in found.items():
            assert dataclasses.is_dataclass(reg.cls.Options), (kind, name)
            for option in plugins.options_of(reg.cls):
                assert option.help, f"{kind} {name!r}: option {option.name} has no help"


def test_create_converts_command_line_strings_to_the_declared_types():
    sift = plugins.create("matcher", "sift", max_size="320", ratio="0.5", mutual="false")
    assert (sift.options.max_size, sift.options.ratio, sift.options.mutual) == (320, 0.5, False)
    apd = plugins.create("mvs_backend", "apd-mvs", depth_range="[1, 5.5]", timeout_s="none",
                         device="cuda:1")
    assert apd.options.depth_range == (1.0, 5.5) and apd.options.timeout_s is None
    assert apd.gpu_index == 1  # from the device, as `colmask mvs --device cuda:1` gives it
    openmvs = plugins.create("mvs_backend", "openmvs", extra_args="--number-views 8")
    assert openmvs.options.extra_args == ("--number-views", "8")
    folder = plugins.create("segmenter", "folder", masks_from="~/m")
    assert folder.masks_from == Path("~/m").expanduser()


@pytest.mark.parametrize("kind, name, options, message", [
    ("matcher", "sift", {"speed": 3},
     "matcher 'sift' does not take option(s) speed; it takes: max_size, max_features"),
    ("matcher", "sift", {"mutual": "perhaps"}, "matcher 'sift' option mutual: 'perhaps' is not"),
    ("matcher", "sift", {"max_size": "big"}, "matcher 'sift' option max_size:"),
    ("mvs_backend", "openmvs", {"depth_range": (1, 2)},
     "mvs backend 'openmvs' does not take option(s) depth_range"),
    ("depth_filter", "colmap", {"max_depth": 3}, "depth filter 'colmap' does not take option"),
    ("segmenter", "geometry", {"matcher_options": "{"}, "option matcher_options:"),
])
def test_create_names_the_component_and_the_bad_option(kind, name, options, message):
    from colmask.errors import ColmaskError

    with pytest.raises(ColmaskError, match=None) as err:
        plugins.create(kind, name, **options)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_geometry_builds_its_matcher_through_create_with_the_presets_options():
    geometry = plugins.create("segmenter", "geometry")
    assert (geometry.matcher.options.max_size, geometry.matcher.options.max_features) == (
        800, 2048)
    fast = plugins.create("segmenter", "geometry", preset="fast",
                          matcher_options='{"max_features": 512}')
    assert (fast.matcher.options.max_size, fast.matcher.options.max_features) == (640, 512)


def test_direct_construction_follows_the_same_rule():
    from colmask.masks.matchers import SiftMatcher

    base = SiftMatcher.Options(max_size=256)
    assert SiftMatcher(base, ratio=0.7).options == SiftMatcher.Options(max_size=256, ratio=0.7)
    with pytest.raises(TypeError, match="'sift'"):
        SiftMatcher(speed=3)


def test_colmask_plugins_name_lists_each_component_of_that_name(capsys):
    from colmask.cli import main

    assert main(["plugins", "colmap", "--json"]) == 0
    found = {e["kind"]: e for e in json.loads(capsys.readouterr().out)}
    assert set(found) == {"mvs_backend", "depth_filter"}
    options = {o["option"]: o for o in found["mvs_backend"]["options"]}
    assert options["device"]["default"] == "cuda" and options["depth_range"]["unit"] == "m"
    assert found["depth_filter"]["options"] == []
    assert main(["plugins", "nope"]) == 2
    assert "no component 'nope'; installed:" in capsys.readouterr().err


def test_mvs_option_reaches_the_backend_and_a_bad_one_is_refused_before_any_work(tmp_path,
                                                                               capsys):
    from colmask.cli import main

    dense = tmp_path / "dense"
    dense.mkdir()
    missing = tmp_path / "no" / "APD"
    assert main(["mvs", str(dense), "--backend", "apd-mvs", "--option",
                 f"apd_binary={missing}"]) == 2
    assert str(missing) in capsys.readouterr().err  # the binary the option named
    assert main(["mvs", str(dense), "--backend", "apd-mvs", "--option", "binary=x"]) == 2
    err = capsys.readouterr().err
    assert "mvs backend 'apd-mvs' does not take option(s) binary; it takes:" in err
    assert "apd_binary" in err and not (dense / "apd").exists()


def test_fuse_option_sets_a_fusion_option_and_names_a_bad_one(tmp_path, capsys):
    from colmask.cli import main

    assert main(["fuse", str(tmp_path), "-o", str(tmp_path / "c.ply"),
                 "--option", "num_source=3"]) == 2
    assert "fuse does not take option(s) num_source; it takes:" in capsys.readouterr().err


def test_a_component_whose_options_are_no_dataclass_is_refused_naming_the_plugin():
    class Loose(FakeSegmenter):
        name = "loose"
        Options = dict

    class LoosePlugin:
        @hookimpl
        def register_segmenters(self, register):
            register(Loose)

    pm = plugins.get_plugin_manager()
    plugin = LoosePlugin()
    pm.register(plugin, name="loose-plugin")
    try:
        plugins.invalidate()
        with pytest.warns(plugins.PluginWarning, match="loose-plugin.*Options is not a dataclass"):
            assert "loose" not in plugins.registry()["segmenter"]
    finally:
        pm.unregister(plugin)
