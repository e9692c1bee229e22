"""Atomic writes and the output-folder rules."""

from __future__ import annotations

import pytest

from colmask.errors import ColmaskError
from colmask.files import (
    INCOMPLETE,
    atomic_path,
    finish_output,
    prepare_output,
    refuse_existing_file,
    write_json,
)


def test_atomic_path_leaves_old_file_on_failure(tmp_path):
    target = tmp_path / "a.json"
    write_json(target, {"v": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text().strip().startswith("{") and '"v": 1' in target.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_prepare_output_new_resume_refuse_overwrite(tmp_path):
    out = prepare_output(tmp_path / "o")
    assert (out / INCOMPLETE).exists()
    (out / "x").write_text("1")
    assert prepare_output(out) == out  # incomplete: resumed, file kept
    assert (out / "x").exists()
    finish_output(out)
    with pytest.raises(ColmaskError, match="--overwrite"):
        prepare_output(out)
    prepare_output(out, overwrite=True)
    assert not (out / "x").exists() and (out / INCOMPLETE).exists()


def test_prepare_output_refuses_overlap_with_input(tmp_path):
    with pytest.raises(ColmaskError, match="overlaps input"):
        prepare_output(tmp_path / "images" / "m", inputs=[tmp_path / "images"])
    with pytest.raises(ColmaskError, match="overlaps input"):
        prepare_output(tmp_path, inputs=[tmp_path / "images"], overwrite=True)


def test_refuse_existing_file(tmp_path):
    path = tmp_path / "cloud.ply"
    assert refuse_existing_file(path) == path
    path.write_text("x")
    with pytest.raises(ColmaskError, match="already exists"):
        refuse_existing_file(path)
    assert refuse_existing_file(path, overwrite=True) == path
