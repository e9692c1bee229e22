"""Disk full and unwritable outputs: a failed write keeps the previous file and names the one it
could not write, in one ColmaskError line.

Tests run as root in CI, where chmod does not stop a write, so failures are made at the OS layer:
``os.replace`` or ``os.write`` raising ENOSPC, a file where a folder should be, and (where the
machine allows mounting) a real tmpfs that fills up.
"""

from __future__ import annotations

import errno
import os
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest

from colmask import files
from colmask.errors import ColmaskError
from colmask.io.depth_maps import read_array, write_array
from colmask.io.mask_files import read_mask, write_mask


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


WRITERS = {
    "bytes": lambda p: files.write_bytes(p, b"new" * 1000),
    "json": lambda p: files.write_json(p, {"new": list(range(1000))}),
    "image": lambda p: files.write_image(p, np.full((40, 50), 7, np.uint8)),
    "mask": lambda p: write_mask(p, np.ones((40, 50), bool)),
    "depth": lambda p: write_array(p, np.ones((40, 50), np.float32)),
}
SUFFIX = {"bytes": ".bin", "json": ".json", "image": ".png", "mask": ".png", "depth": ".bin"}


def _leftovers(folder: Path, keep: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p != keep]


@pytest.mark.parametrize("kind", sorted(WRITERS))
@pytest.mark.parametrize("layer", ["replace", "write"])
def test_disk_full_keeps_the_previous_file_and_names_it(tmp_path, monkeypatch, kind, layer):
    path = tmp_path / f"out{SUFFIX[kind]}"
    path.write_bytes(b"previous")
    if layer == "replace":
        monkeypatch.setattr(os, "replace", _enospc)
    else:  # the data itself cannot be written (pathlib's write_bytes ends in os.write)
        real_open = open

        class FullFile:
            def __init__(self, f):
                self.f = f

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()

            def write(self, data):
                _enospc()

        def full_open(file, mode="r", *args, **kwargs):
            f = real_open(file, mode, *args, **kwargs)
            return FullFile(f) if "w" in mode and Path(file).parent == tmp_path else f

        monkeypatch.setattr("io.open", full_open)
        monkeypatch.setattr("builtins.open", full_open)
    with pytest.raises(ColmaskError) as info:
        WRITERS[kind](path)
    message = str(info.value)
    assert str(path) in message and "No space left" in message and "\n" not in message
    monkeypatch.undo()
    assert path.read_bytes() == b"previous"
    assert _leftovers(tmp_path, path) == []  # no temporary sibling left behind


def test_a_file_where_the_folder_should_be(tmp_path):
    (tmp_path / "masks").write_bytes(b"not a folder")
    with pytest.raises(ColmaskError, match="masks"):
        write_mask(tmp_path / "masks" / "a.jpg.png", np.ones((4, 4), bool))
    with pytest.raises(ColmaskError, match="not a folder"):
        files.prepare_output(tmp_path / "masks")
    with pytest.raises(ColmaskError, match="masks"):
        files.prepare_output(tmp_path / "masks" / "sub")
    assert (tmp_path / "masks").read_bytes() == b"not a folder"


def test_a_folder_where_the_file_should_be(tmp_path):
    (tmp_path / "report.json").mkdir()
    (tmp_path / "report.json" / "keep").write_bytes(b"x")
    with pytest.raises(ColmaskError, match="report.json"):
        files.write_json(tmp_path / "report.json", {"a": 1})
    assert (tmp_path / "report.json" / "keep").read_bytes() == b"x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_other_errors_inside_the_block_still_clean_up(tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"previous")
    with pytest.raises(ValueError), files.atomic_path(path) as tmp:
        tmp.write_bytes(b"half")
        raise ValueError("encoder failed")
    assert path.read_bytes() == b"previous" and _leftovers(tmp_path, path) == []


@pytest.fixture()
def small_tmpfs(tmp_path):
    """A real 64 KiB filesystem; skipped where mounting is not allowed."""
    mount = tmp_path / f"full-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                          capture_output=True)
    if done.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def test_a_real_full_disk(small_tmpfs):
    depth = small_tmpfs / "stereo" / "a.png.geometric.bin"
    write_array(depth, np.full((20, 30), 2.0, np.float32))
    mask = write_mask(small_tmpfs / "a.png.png", np.ones((20, 30), bool))
    before = depth.read_bytes(), mask.read_bytes()
    with pytest.raises(ColmaskError, match="a.png.geometric.bin.*No space left"):
        write_array(depth, np.ones((200, 300), np.float32))  # 240 kB into 64 KiB
    noise = np.random.default_rng(0).random((1000, 1000)) > 0.5  # ~125 kB as PNG
    with pytest.raises(ColmaskError, match="a.png.png.*No space left"):
        write_mask(mask, noise)
    assert (depth.read_bytes(), mask.read_bytes()) == before
    np.testing.assert_array_equal(read_array(depth), np.full((20, 30), 2.0, np.float32))
    assert read_mask(mask).all()
    assert sorted(p.name for p in small_tmpfs.rglob("*") if p.is_file()) == [
        "a.png.geometric.bin", "a.png.png"]
