"""Image sequences: ordering, normalisation and every kind of bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.images import SkippedFileWarning, list_images, natural_key, read_image


def _write(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def test_natural_order_and_colmap_relative_names(tmp_path):
    for name in ["f10.png", "f2.png", "f1.png", "sub/f3.png", "Sub2/a.png"]:
        _write(tmp_path / name, np.zeros((4, 6, 3), np.uint8))
    seq = list_images(tmp_path)
    assert seq.names == ("f1.png", "f2.png", "f10.png", "sub/f3.png", "Sub2/a.png")
    assert seq.size == (6, 4)
    assert natural_key("frame2") < natural_key("frame10")


def test_grayscale_rgba_and_16bit_are_normalised(tmp_path):
    gray = np.full((3, 5), 200, np.uint8)
    rgba = np.zeros((3, 5, 4), np.uint8)
    rgba[..., 2] = 255  # red in BGRA
    rgba[..., 3] = 7
    deep = np.full((3, 5, 3), 65535, np.uint16)
    _write(tmp_path / "gray.png", gray)
    _write(tmp_path / "rgba.png", rgba)
    _write(tmp_path / "deep.png", deep)
    assert read_image(tmp_path / "gray.png").shape == (3, 5, 3)
    assert (read_image(tmp_path / "gray.png") == 200).all()
    assert read_image(tmp_path / "rgba.png")[0, 0].tolist() == [255, 0, 0]
    assert read_image(tmp_path / "deep.png").dtype == np.uint8
    assert (read_image(tmp_path / "deep.png") == 255).all()


def test_empty_missing_and_only_non_images(tmp_path):
    with pytest.raises(ColmaskError, match="not found"):
        list_images(tmp_path / "nope")
    with pytest.raises(ColmaskError, match="no images"):
        list_images(tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    with (
        pytest.warns(SkippedFileWarning, match="notes.txt"),
        pytest.raises(ColmaskError, match="no images"),
    ):
        list_images(tmp_path)


def test_non_image_files_are_skipped_with_a_warning(tmp_path):
    _write(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "readme.md").write_text("x")
    with pytest.warns(SkippedFileWarning, match="readme.md"):
        assert list_images(tmp_path).names == ("a.png",)


def test_corrupt_image_names_the_file(tmp_path):
    _write(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "b.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with pytest.raises(ColmaskError, match="b.jpg"):
        list_images(tmp_path)


def test_truncated_image_fails_on_read_naming_it(tmp_path):
    ok, data = cv2.imencode(
        ".png", np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)
    )
    (tmp_path / "t.png").write_bytes(data.tobytes()[:200])
    with pytest.raises(ColmaskError, match="t.png"):
        list_images(tmp_path).read(0)


def test_mixed_sizes_are_an_error_unless_allowed(tmp_path):
    _write(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    _write(tmp_path / "b.png", np.zeros((5, 4, 3), np.uint8))
    with pytest.raises(ColmaskError, match="mixed sizes.*b.png is 4x5"):
        list_images(tmp_path)
    seq = list_images(tmp_path, allow_mixed_sizes=True)
    assert seq.sizes == ((4, 4), (4, 5))
    with pytest.raises(ColmaskError, match="mixed sizes"):
        _ = seq.size
