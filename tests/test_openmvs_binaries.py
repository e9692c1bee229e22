"""The ``openmvs`` backend against the REAL InterfaceCOLMAP and DensifyPointCloud.

The stand-in (tests/fakes/fake_openmvs.py) covers the run path everywhere; this test
checks that real OpenMVS binaries (tested: v2.3.0, CPU build) accept what colmask gives
them and that the converted maps hold the true depths of a synthetic crane sequence.
OpenMVS is an external program that users build themselves: without
``COLMASK_OPENMVS_BIN`` (the folder of both binaries) the test is skipped, saying so.

    COLMASK_OPENMVS_BIN=/path/to/openMVS/build/bin pytest -m slow -k openmvs
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from toy_dense_scene import synth_workspace

from colmask.dense.external.openmvs import ENV, OpenMVSBackend
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array
from colmask.io.mask_files import colmap_mask_name, read_mask

THREADS = ("--max-threads", "1")  # small enough at 1 thread; leaves the other cores alone


@pytest.fixture(scope="module")
def openmvs_bin() -> Path:
    folder = os.environ.get(ENV)
    if not folder:
        pytest.skip(f"OpenMVS binaries not available: set {ENV} to the folder of "
                    "InterfaceCOLMAP and DensifyPointCloud")
    return Path(folder)  # set but wrong: the backend's own error fails the test


@pytest.fixture(scope="module")
def crane(tmp_path_factory) -> tuple[Path, Path]:
    """(sequence, workspace): 6 frames of crane-small at 320x180, its true model, GT masks."""
    from colmask.synth import generate

    root = tmp_path_factory.mktemp("openmvs-real")
    seq = generate(root / "seq", preset="crane-small", frames=6, seed=0)
    return seq, synth_workspace(seq, root / "dense")


def _true_normals(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """([H x W x 3] camera-frame normals facing the camera, [H x W x 3] pixel rays) of a
    z-depth map, from its gradients (as tests/test_depth_filters.py builds them)."""
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # COLMAP pixel centres
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
    points = rays * depth[..., None]
    normal = np.cross(np.gradient(points, axis=0), np.gradient(points, axis=1))
    normal /= np.linalg.norm(normal, axis=2, keepdims=True) + 1e-12
    normal *= -np.sign(np.sum(normal * rays, 2, keepdims=True))
    return normal, rays


def _compare(seq: Path, ws: Path, step: int = 1) -> dict:
    """Converted maps against the true depth on mask-valid pixels; ``step`` > 1 for maps
    that many times smaller (pixel i of such a map covers true pixels step*i..)."""
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    rel, angle, share, leaked = [], [], [], 0
    for image in rec.images.values():
        name = image.name
        depth = read_array(depth_map_path(ws, name))
        normal = read_array(normal_map_path(ws, name))
        true = np.load(seq / "gt" / "depth" / f"{Path(name).stem}.npy")
        valid = read_mask(seq / "gt" / "masks" / colmap_mask_name(name))
        true_normal, rays = _true_normals(true, rec.cameras[image.camera_id].calibration_matrix())
        # the true pixel nearest to the centre of each map pixel
        pick = (slice(step // 2, None, step),) * 2
        true, valid = true[pick], valid[pick]
        true_normal, rays = true_normal[pick], rays[pick]
        assert depth.shape == true.shape and normal.shape == (*true.shape, 3)
        leaked += int((depth[~valid] != 0).sum() + (normal[~valid] != 0).any(axis=-1).sum())
        has = depth > 0
        share.append(has[valid].mean())
        both = has & valid & (true > 0)
        rel.append(np.abs(depth[both] - true[both]) / true[both])
        n = normal[both]
        assert np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-3)  # unit normals
        assert (np.sum(n * rays[both], -1) < 0).mean() > 0.99  # camera frame, facing it
        cos = np.clip(np.sum(n * true_normal[both], -1), -1, 1)
        angle.append(np.degrees(np.arccos(cos)))
    rel, angle = np.concatenate(rel), np.concatenate(angle)
    return {"share": float(np.mean(share)), "median_rel": float(np.median(rel)),
            "p90_rel": float(np.percentile(rel, 90)), "median_angle": float(np.median(angle)),
            "leaked": leaked}


@pytest.mark.slow
@pytest.mark.integration
def test_openmvs_binaries_match_the_true_depth(openmvs_bin, crane, tmp_path, monkeypatch):
    seq, ws = crane
    # a relative workspace, run from elsewhere: OpenMVS reads relative paths from its -w
    # folder and writes its own logs into it, so colmask must hand it absolute ones
    monkeypatch.chdir(ws.parent)
    backend = OpenMVSBackend(openmvs_bin=str(openmvs_bin), extra_args=THREADS)
    stereo = backend.run(Path(ws.name), Path(ws.name) / "masks")
    assert stereo == ws / "stereo"
    assert not list(ws.parent.glob("*.log"))  # OpenMVS's <App>-<time>.log stayed in openmvs/
    assert backend.report()["images"] == 6

    full = _compare(seq, ws)
    assert full["leaked"] == 0, full  # masked pixels: no depth, no normal
    assert full["share"] > 0.3, full  # v2.3.0 CPU: 0.57 of the mask-valid pixels
    assert full["median_rel"] < 0.003, full  # v2.3.0 CPU: 0.00045 (p90 0.0017)
    assert full["p90_rel"] < 0.02, full
    assert full["median_angle"] < 10, full  # v2.3.0 CPU: 2.5 deg

    # at --resolution-level 1 OpenMVS stores the depth map's size as the image size; its
    # --min-resolution (640 px) would keep a 320 px image at full size
    OpenMVSBackend(openmvs_bin=str(openmvs_bin), resolution_level=1,
                   extra_args=(*THREADS, "--min-resolution", "80")).run(ws, ws / "masks")
    half = _compare(seq, ws, step=2)
    assert half["leaked"] == 0, half
    assert half["share"] > 0.3, half
    assert half["median_rel"] < 0.005, half
