"""ETH3D-style dense metrics and floater counts on hand-made clouds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.evaluate.dense import evaluate, evaluate_points, middle
from colmask.io.ply import write_ply


def _grid(z=0.0, step=0.05, size=2.0):
    g = np.arange(0, size, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def _save(path, xyz):
    n = len(xyz)
    write_ply(
        path,
        xyz.astype(np.float32),
        np.tile([0, 0, 1.0], (n, 1)).astype(np.float32),
        np.zeros((n, 3), np.uint8),
    )
    return path


def test_identical_clouds_score_one():
    gt = _grid()
    r = evaluate_points(gt, gt, tolerances=(0.01, 0.1))
    assert all(t["f1"] == 1.0 for t in r["per_tolerance"])


def test_offset_cloud_by_tolerance():
    gt = _grid()
    r = evaluate_points(_grid(z=0.15), gt, tolerances=(0.1, 0.2, 0.5))
    acc = {t["tolerance"]: t["accuracy"] for t in r["per_tolerance"]}
    assert acc[0.1] == 0.0 and acc[0.2] == 1.0
    assert r["middle_tolerance"] == 0.2 == middle((0.5, 0.1, 0.2))


def test_half_cloud_has_half_completeness():
    gt = _grid()
    half = gt[gt[:, 0] < 1.0 - 1e-9]
    r = evaluate_points(half, gt, tolerances=(0.01,))
    t = r["per_tolerance"][0]
    assert t["accuracy"] == 1.0 and t["completeness"] == pytest.approx(0.5, abs=0.01)
    assert t["f1"] == pytest.approx(2 * 0.5 / 1.5, abs=0.01)


def test_floaters_are_counted():
    gt = _grid()
    occluder = np.array([[1.0, 1.0, 5.0], [1.0, 1.05, 5.0]])
    cloud = np.concatenate([gt, occluder + [0, 0, 0.01], [[1.0, 1.0, 20.0]]])
    r = evaluate_points(cloud, gt, occluder, tolerances=(0.05, 0.1, 0.2))
    assert r["occluder_floaters"] == 2 and r["far_points"] == 1
    r0 = evaluate_points(cloud, gt, None, tolerances=(0.05, 0.1, 0.2))
    assert r0["occluder_floaters"] is None and r0["far_points"] == 3


def test_points_from_masked_pixels_are_counted(tmp_path):
    """Reference pixels (CLOUD.ref.npz) on a masked pixel count, off the surface as floaters;
    a map at half the image size is scaled up to the mask's pixels."""
    from colmask.dense.fusion import reference_path

    gt = _save(tmp_path / "gt.ply", _grid())
    cloud = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 3.0], [0.5, 0.5, 3.0], [0.2, 0.2, 0.0]])
    path = _save(tmp_path / "cloud.ply", cloud)
    masks = tmp_path / "masks"
    masks.mkdir()
    mask = np.full((40, 60), 255, np.uint8)
    mask[10:20, 30:40] = 0  # the occluder of image b
    import cv2

    cv2.imwrite(str(masks / "a.png.png"), np.full((40, 60), 255, np.uint8))
    cv2.imwrite(str(masks / "b.png.png"), mask)
    # points 0, 1 from b's masked pixels (map px (16, 7) -> image px (33, 15)), 2 from b's
    # valid pixel, 3 from a
    np.savez(reference_path(path), names=np.array(["a.png", "b.png"]), image=[1, 1, 1, 0],
             xy=[[16, 7], [17, 8], [2, 2], [16, 7]], image_size=[[60, 40], [60, 40]],
             map_size=[[30, 20], [30, 20]])
    r = evaluate(path, gt, tolerances=(0.05, 0.1, 0.2), masks=masks)
    assert r["occluder_pixel_points"] == 2 and r["occluder_pixel_floaters"] == 1
    (tmp_path / "cloud.ref.npz").unlink()
    with pytest.raises(ColmaskError, match="ref.npz"):
        evaluate(path, gt, masks=masks)


def test_empty_cloud_and_bad_tolerances():
    gt = _grid()
    r = evaluate_points(np.zeros((0, 3)), gt, tolerances=(0.1,))
    assert r["per_tolerance"][0]["f1"] == 0.0 and r["points"] == 0
    with pytest.raises(ColmaskError):
        evaluate_points(gt, gt, tolerances=(0.0,))


def test_cli_eval_dense_with_json(tmp_path, capsys):
    gt = _save(tmp_path / "gt.ply", _grid())
    occ = _save(tmp_path / "occ.ply", np.array([[1.0, 1.0, 5.0]]))
    cloud = _save(tmp_path / "cloud.ply", np.concatenate([_grid(z=0.01), [[1.0, 1.0, 5.0]]]))
    out = tmp_path / "m.json"
    code = main(
        [
            "eval",
            "dense",
            str(cloud),
            str(gt),
            "--occluder",
            str(occ),
            "--tolerances",
            "0.05",
            "0.1",
            "0.2",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    result = json.loads(out.read_text())
    assert result["occluder_floaters"] == 1 and result["tolerances"] == [0.05, 0.1, 0.2]
    assert "occluder_floaters 1" in capsys.readouterr().out
    assert evaluate(cloud, gt)["points"] == len(_grid()) + 1
    assert main(["eval", "dense", str(tmp_path / "missing.ply"), str(gt)]) == 2
