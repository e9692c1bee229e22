"""Report figures: overlays, the cloud renderer's projection, charts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colmask.reports import figures


def test_mask_overlay_tints_only_invalid_pixels():
    image = np.full((20, 30, 3), 100, np.uint8)
    valid = np.ones((20, 30), bool)
    valid[5:10, 5:10] = False
    out = figures.mask_overlay(image, valid)
    assert out[7, 7, 0] > 150 and (out[15, 20] == 100).all()
    with pytest.raises(ValueError):
        figures.mask_overlay(image, valid[:10])


def test_render_cloud_projects_points_where_the_camera_sees_them():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    cam_from_world = np.hstack([np.eye(3), np.zeros((3, 1))])
    points = np.array([[0.0, 0.0, 2.0], [0.5, 0.2, 5.0], [0.0, 0.0, -1.0]])  # last is behind
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    img = figures.render_cloud(points, colors, K, cam_from_world, size=(100, 80), point_px=1)
    assert img[40, 50].tolist() == [255, 0, 0]
    assert img[44, 60].tolist() == [0, 255, 0]  # u = 50 + 100*0.5/5, v = 40 + 100*0.2/5
    assert (img == [0, 0, 255]).all(axis=2).sum() == 0


def test_nearer_points_hide_farther_ones():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    cam_from_world = np.hstack([np.eye(3), np.zeros((3, 1))])
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 9.0]])
    colors = np.array([[255, 0, 0], [0, 255, 0]], np.uint8)
    img = figures.render_cloud(points[::-1], colors[::-1], K, cam_from_world, (100, 80), 1)
    assert img[40, 50].tolist() == [255, 0, 0]


def test_overview_view_looks_at_a_slab_from_the_viewer_side():
    rng = np.random.default_rng(0)
    slab = np.c_[rng.uniform(-10, 10, 40000), rng.uniform(-5, 5, 40000), rng.normal(0, 0.1, 40000)]
    K, cam_from_world = figures.overview_view(slab, (200, 100), viewer=np.array([0, 0, 50.0]))
    forward = cam_from_world[2, :3]
    assert forward[2] == pytest.approx(-1, abs=0.05)  # looks down at the slab from above
    img = figures.render_cloud(slab, None, K, cam_from_world, (200, 100))
    covered = (img != 255).any(axis=2).mean()
    assert covered > 0.5  # the slab fills the frame


def test_bar_chart_and_tile_shapes():
    chart = figures.bar_chart(["a", "b"], [1.0, 3.0])
    assert chart.shape[1] == 640 and chart.dtype == np.uint8
    sheet = figures.tile([np.zeros((10, 20, 3), np.uint8)] * 3, columns=2, captions=list("abc"))
    assert sheet.shape == (2 * (10 + 22), 40, 3)


def test_save_png_writes_rgb(tmp_path):
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0] = 255
    path = figures.save_png(tmp_path / "x", rgb)
    assert path.suffix == ".png" and cv2.imread(str(path))[0, 0].tolist() == [0, 0, 255]
