"""Mask files in COLMAP and OpenMVS naming, polarity and atomic writes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.io.mask_files import (
    check_openmvs_names,
    colmap_mask_name,
    find_masks,
    openmvs_mask_name,
    read_mask,
    read_masks,
    write_mask,
)


def test_names():
    assert colmap_mask_name("sub/a.jpg") == "sub/a.jpg.png"
    assert colmap_mask_name("a.png") == "a.png.png"
    assert openmvs_mask_name("sub/a.jpg") == "a.mask.png"
    with pytest.raises(ColmaskError, match="both map to OpenMVS mask a.mask.png"):
        check_openmvs_names(["x/a.jpg", "y/a.jpg"])


def test_write_then_read_keeps_polarity(tmp_path):
    valid = np.ones((5, 7), bool)
    valid[1:3, 2:5] = False
    path = write_mask(tmp_path / "sub" / "a.jpg.png", valid)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and raw.ndim == 2
    assert set(np.unique(raw)) == {0, 255}
    assert (raw[1:3, 2:5] == 0).all()
    np.testing.assert_array_equal(read_mask(path, (7, 5)), valid)
    assert not list(tmp_path.rglob(".*"))  # no temp file left behind


def test_size_mismatch_and_corrupt_mask_name_the_file(tmp_path):
    path = write_mask(tmp_path / "a.jpg.png", np.ones((5, 7), bool))
    with pytest.raises(ColmaskError, match=r"a.jpg.png is 7x5 but its image is 8x5"):
        read_mask(path, (8, 5))
    (tmp_path / "b.jpg.png").write_bytes(b"garbage")
    with pytest.raises(ColmaskError, match="b.jpg.png"):
        read_mask(tmp_path / "b.jpg.png")


def test_missing_masks_are_all_listed(tmp_path):
    write_mask(tmp_path / "a.jpg.png", np.ones((2, 2), bool))
    with pytest.raises(ColmaskError, match=r"2 image\(s\) have no mask.*b.jpg, sub/c.jpg"):
        find_masks(tmp_path, ["a.jpg", "b.jpg", "sub/c.jpg"])
    assert len(read_masks(tmp_path, ["a.jpg"], [(2, 2)])) == 1


def test_failed_write_raises_and_leaves_nothing(tmp_path):
    target = tmp_path / "ro"
    target.mkdir()
    (target / "x.png").mkdir()  # a folder where the file should go: the rename must fail
    with pytest.raises(ColmaskError, match="x.png"):
        write_mask(target / "x.png", np.ones((2, 2), bool))
    assert [p.name for p in target.iterdir()] == ["x.png"]
    with pytest.raises(ValueError, match="H x W"):
        write_mask(tmp_path / "y.png", np.ones((2, 2, 3), bool))


def test_png_writes_survive_pycolmap_loaded_first(tmp_path):
    """pycolmap's bundled zlib breaks OpenCV's PNG encoder unless colmask loads cv2 first."""
    import subprocess
    import sys

    code = (
        "import colmask, pycolmap, numpy as np; from colmask.io.mask_files import write_mask; "
        f"write_mask({str(tmp_path / 'm.png')!r}, np.ones((40, 40), bool))"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    assert read_mask(tmp_path / "m.png").all()
