"""The plugin packages' metadata, checked without installing them or their heavy deps.

Each plugin folder must be an installable package whose ``colmask`` entry point
names an existing module, and the components it defines must be exactly the
ones ``colmask.plugins.PLUGIN_PACKAGES`` sends users to it for.
"""

from __future__ import annotations

import ast
import importlib.metadata
import json
import subprocess
import sys
from pathlib import Path

import pytest

from colmask.plugins import PLUGIN_PACKAGES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
#: the tutorial's package (docs/writing-plugins.md), installed by tests/test_example_plugin.py
EXAMPLE = HERE / "colmask-example"
PLUGINS = sorted(p.parent for p in HERE.glob("colmask-*/pyproject.toml") if p.parent != EXAMPLE)


def _component_names(package: Path) -> set[str]:
    """``name = "..."`` class attributes of the classes defined in a package's modules."""
    names = set()
    for module in package.rglob("*.py"):
        for node in ast.walk(ast.parse(module.read_text())):
            if isinstance(node, ast.ClassDef):
                for stmt in node.body:
                    if (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1
                            and getattr(stmt.targets[0], "id", None) == "name"
                            and isinstance(stmt.value, ast.Constant)):
                        names.add(stmt.value.value)
    return names


def test_every_known_plugin_has_its_plugin_folder():
    assert {p.name for p in PLUGINS} == set(PLUGIN_PACKAGES.values())


@pytest.mark.parametrize("folder", PLUGINS, ids=lambda p: p.name)
def test_plugin_package_metadata(folder):
    meta = tomllib.loads((folder / "pyproject.toml").read_text())
    project = meta["project"]
    assert project["name"] == folder.name
    assert "colmask" in project["dependencies"]
    (entry_name, target), = project["entry-points"]["colmask"].items()
    # colmask looks the plugin's version up by the entry point's name
    assert entry_name == folder.name
    module = folder / (target.replace(".", "/") + ".py")
    assert module.is_file(), f"{target} of {folder.name} does not exist"
    assert "hookimpl" in module.read_text() and "from colmask import hookimpl" in module.read_text()
    assert (folder / "README.md").is_file() and list((folder / "tests").glob("test_*.py"))

    expected = {name for name, package in PLUGIN_PACKAGES.items() if package == folder.name}
    package = folder / target.split(".")[0]
    assert _component_names(package) == expected
    # the package brings its heavy dependencies; the core has no extra for it (one way)
    assert [d for d in project["dependencies"] if d != "colmask"], f"{folder.name} needs nothing"
    core_extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    assert folder.name.removeprefix("colmask-") not in core_extras


def test_example_package_metadata():
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    assert project["name"] == EXAMPLE.name and project["dependencies"] == ["colmask"]
    (entry_name, target), = project["entry-points"]["colmask"].items()
    assert entry_name == EXAMPLE.name
    assert (EXAMPLE / (target.replace(".", "/") + ".py")).is_file()
    assert _component_names(EXAMPLE / "colmask_example") == {
        "example-brightness", "example-max-depth"}
    assert not set(PLUGIN_PACKAGES) & {"example-brightness", "example-max-depth"}


def test_install_script_parses():
    subprocess.run(["bash", "-n", str(HERE / "install-all.sh")], check=True)
    text = (HERE / "install-all.sh").read_text()
    for folder in PLUGINS:
        assert folder.name in text


@pytest.mark.parametrize(
    "dist, components",
    [
        ("colmask-sam2", {"geometry-sam2": "segmenter", "manual-sam2": "segmenter"}),
        ("colmask-lightglue", {"lightglue": "matcher"}),
        ("colmask-yolo", {"yolo-box-ultralytics": "segmenter"}),
        ("colmask-text", {"text-prompt": "segmenter"}),
    ],
)
def test_colmask_plugins_lists_an_installed_plugin(
    dist, components, monkeypatch, capsys, fresh_registry
):
    """Through its real entry point: ``colmask plugins`` names its components and version."""
    try:
        version = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        pytest.skip(f"{dist} is not installed as a distribution")
    from colmask.cli import main

    monkeypatch.setenv("COLMASK_LOAD_PLUGINS", dist)
    fresh_registry.reset()
    assert main(["plugins", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    for name, kind in components.items():
        assert rows[name]["plugin"] == dist and rows[name]["version"] == version
        assert rows[name]["kind"] == kind
