"""``colmask eval sparse``: registration and pose errors after Sim(3) alignment."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from colmask.errors import ColmaskError
from colmask.evaluate.sparse import align, evaluate


def synthetic_model(frames: int = 8, seed: int = 0) -> pycolmap.Reconstruction:
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_frames_per_rig = frames
    options.num_points3D = 200
    pycolmap.set_random_seed(seed)
    return pycolmap.synthesize_dataset(options)


def _write(model: pycolmap.Reconstruction, path):
    path.mkdir(parents=True)
    model.write(str(path))
    return path


SIM = pycolmap.Sim3d(3.5, pycolmap.Rotation3d(np.array([0.3, -1.1, 0.4])), np.array([5.0, -2, 9]))


@pytest.fixture()
def gt(tmp_path):
    return _write(synthetic_model(), tmp_path / "gt")


def test_a_similarity_transformed_copy_has_zero_error(tmp_path, gt):
    est = pycolmap.Reconstruction(str(gt))
    est.transform(SIM)
    result = evaluate(_write(est, tmp_path / "est"), gt)
    assert result["fraction_registered"] == 1.0 and result["aligned"]
    assert result["center_error_rel"]["max"] < 1e-6
    assert result["rotation_error_deg"]["max"] < 1e-4
    assert result["sim3_scale"] == pytest.approx(1 / 3.5, rel=1e-6)


def test_rotation_error_is_measured(tmp_path, gt):
    """A model whose cameras all turn by 2 deg about their own centres (world unchanged)."""
    est = pycolmap.Reconstruction(str(gt))
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.radians([0.0, 2.0, 0.0])), np.zeros(3))
    for frame in est.frames.values():
        centre = frame.rig_from_world.inverse().translation
        rotated = turn * frame.rig_from_world
        # keep the centre: t = -R c
        rotated.translation = -rotated.rotation.matrix() @ centre
        frame.rig_from_world = rotated
    result = evaluate(_write(est, tmp_path / "est"), gt)
    assert result["rotation_error_deg"]["median"] == pytest.approx(2.0, abs=1e-3)
    assert result["center_error_rel"]["max"] < 1e-6


def test_missing_images_lower_the_fraction(tmp_path, gt):
    est = pycolmap.Reconstruction(str(gt))
    for frame_id in sorted(est.reg_frame_ids())[:2]:
        est.deregister_frame(frame_id)
    result = evaluate(_write(est, tmp_path / "est"), gt)
    assert result["registered_images"] == result["gt_images"] - 2
    assert result["fraction_registered"] == pytest.approx(6 / 8)


def test_alignment_ignores_a_misplaced_camera():
    rng = np.random.default_rng(0)
    tgt = rng.uniform(-10, 10, (20, 3))
    src = (tgt - 1.0) / 2.0
    src[3] += 50.0  # one camera far off
    sim, inliers = align(src, tgt, threshold=0.1)
    assert not inliers[3] and inliers.sum() == 19
    m = np.asarray(sim.matrix())
    np.testing.assert_allclose((src @ m[:, :3].T + m[:, 3])[inliers], tgt[inliers], atol=1e-6)


def test_fewer_than_three_registered_images_is_reported_not_aligned(tmp_path, gt):
    est = copy.deepcopy(pycolmap.Reconstruction(str(gt)))
    for frame_id in sorted(est.reg_frame_ids())[:6]:
        est.deregister_frame(frame_id)
    result = evaluate(_write(est, tmp_path / "est"), gt)
    assert result["registered_images"] == 2 and result["aligned"] is False


def test_missing_model_is_an_error(tmp_path, gt):
    with pytest.raises(ColmaskError, match="model not found"):
        evaluate(tmp_path / "nope", gt)


def test_cli_writes_json(tmp_path, gt):
    out = tmp_path / "e.json"
    run = subprocess.run([sys.executable, "-m", "colmask", "eval", "sparse", str(gt), str(gt),
                          "--json", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "registered" in run.stdout
    assert json.loads(out.read_text())["fraction_registered"] == 1.0


def test_a_collapsed_model_gets_bounded_errors():
    """Most cameras piled on one spot: no minority fit may blow the errors up."""
    rng = np.random.default_rng(1)
    tgt = rng.uniform(-10, 10, (20, 3))
    src = np.zeros_like(tgt) + rng.normal(0, 1e-3, tgt.shape)
    src[:3] = tgt[:3]  # three cameras happen to be right
    sim, inliers = align(src, tgt, threshold=0.2)
    m = np.asarray(sim.matrix())
    errors = np.linalg.norm(src @ m[:, :3].T + m[:, 3] - tgt, axis=1)
    assert inliers.all()  # least squares over all
    assert errors.max() < 2 * np.linalg.norm(tgt.max(0) - tgt.min(0))
