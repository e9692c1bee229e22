"""Installing colmask as users do: no C compiler needed, sdist and wheel, versions shown.

The native PatchMatch kernel (colmask/dense/patchmatch/kernels/ncc.c) is compiled on first
use, never at install time, so a machine without ``cc`` installs the pure-Python wheel and runs the
PyTorch cost instead, saying so in one line.
"""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _without_cc(tmp_path: Path, first: list[Path] = ()) -> dict[str, str]:
    """The environment with no C compiler on PATH: an empty folder after ``first``."""
    empty = tmp_path / "no-cc-bin"
    empty.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "COLMASK_LOAD_PLUGINS")}
    env.update(PATH=os.pathsep.join([*map(str, first), str(empty)]), COLMASK_PROGRESS="0",
               COLMASK_CACHE=str(tmp_path / "cache"))
    assert shutil.which("cc", path=env["PATH"]) is None
    return env


def _toy_workspace(tmp_path: Path) -> Path:
    sys.path.insert(0, str(Path(__file__).parent))
    import toy_dense_scene

    root = tmp_path / "dense"
    toy_dense_scene.build(root, size=(64, 48), n_views=3, box=False)
    return root


def test_mvs_without_a_compiler_on_path_falls_back_in_one_line(tmp_path):
    workspace = _toy_workspace(tmp_path)
    env = _without_cc(tmp_path)
    command = [sys.executable, "-m", "colmask", "mvs", str(workspace), "--preset", "fast"]
    proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    warned = [line for line in proc.stderr.splitlines() if "C compiler" in line]
    assert warned == ["colmask: warning: no C compiler: cc is not on PATH (set CC, or run "
                      "colmask mvs --kernel torch); PatchMatch's cost runs in PyTorch, about "
                      "4 times slower"], proc.stderr
    assert list((workspace / "stereo" / "depth_maps").glob("*.geometric.bin"))
    assert not (tmp_path / "cache").exists()  # nothing was built
    # (--kernel native without a compiler is an error instead: tests/test_native.py)


def test_version_matches_the_installed_distribution(capsys):
    from colmask import __version__
    from colmask.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"colmask {__version__}"
    assert __version__ == importlib.metadata.version("colmask")


def test_plugins_lists_each_component_with_its_version(capsys):
    from colmask import __version__
    from colmask.cli import main

    assert main(["plugins"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["kind", "name", "plugin", "version", "description"]
    yolo = next(line.split() for line in lines if " yolo-box " in line)
    assert yolo[:4] == ["segmenter", "yolo-box", "colmask.masks.segmenters.builtin", __version__]


def test_citation_file_names_the_paper_and_the_software():
    text = (ROOT / "CITATION.cff").read_text()
    assert text.startswith("cff-version: 1.2.0")
    assert "Occluder-Mask-Constrained 3D Reconstruction from Tower-Crane Construction Site " \
           "Imagery" in text
    assert "10.3390/electronics15132883" in text
    version = importlib.metadata.version("colmask")
    assert f'version: "{version}"' in text


@pytest.mark.slow
def test_build_makes_an_sdist_and_a_pure_python_wheel(tmp_path):
    pytest.importorskip("build", reason="python -m build needs the 'build' package (dev extra)")
    src = tmp_path / "src"  # a copy, so that the build leaves nothing in the checkout
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv*", ".git", "*.egg-info", "__pycache__", "build", "dist", "demo-out"))
    proc = subprocess.run([sys.executable, "-m", "build", "--outdir", str(tmp_path / "dist"),
                           str(src)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("colmask-*-py3-none-any.whl")  # no compiled code
    (sdist,) = (tmp_path / "dist").glob("colmask-*.tar.gz")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    assert {"colmask/dense/patchmatch/kernels/ncc.c", "colmask/masks/segmenters/yolo_box.py",
            "colmask/cli/__init__.py"} <= names
    assert not any(n.endswith((".so", ".pyd")) for n in names)
    with tarfile.open(sdist) as archive:
        members = {m.split("/", 1)[1] for m in archive.getnames() if "/" in m}
    assert {"pyproject.toml", "colmask/dense/patchmatch/kernels/ncc.c", "CITATION.cff"} <= members


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_fresh_venv_without_cc_installs_and_runs_the_demo(tmp_path):
    """``pip install .`` from the configured (local) index into a new venv, then
    ``colmask demo`` on the small preset, with no C compiler anywhere on PATH."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    env = _without_cc(tmp_path, [venv / "bin"])
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--disable-pip-version-check",
           "--quiet"]
    # the torch release the project's machines hold (.ci/run's TORCH), as make install does then
    torch = f"torch=={importlib.metadata.version('torch').split('+')[0]}"
    for args in ([torch], [str(ROOT)]):
        proc = subprocess.run([*pip, *args], env=env, capture_output=True, text=True,
                              timeout=1800)
        assert proc.returncode == 0, proc.stderr[-3000:]
    proc = subprocess.run([str(venv / "bin" / "colmask"), "--version"], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.stdout.strip() == f"colmask {importlib.metadata.version('colmask')}"
    proc = subprocess.run([str(venv / "bin" / "colmask"), "demo", "-o", str(tmp_path / "demo"),
                           "--preset", "crane-small"], env=env, capture_output=True, text=True,
                          timeout=3000)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "demo" / "work" / "report.md").is_file()
    assert sum("no C compiler" in line for line in proc.stderr.splitlines()) == 1
