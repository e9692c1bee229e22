"""NaN and +inf depths are no depths: fusion never makes them points, filter-depth zeroes them.

A map is data, read bit for bit (tests/test_fuzz_readers.py), so a map from another MVS,
or a corrupt one, can hold them; ``depth > 0`` alone lets +inf through as a valid depth
(NaN fails every comparison, so only its counts were wrong).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import toy_dense_scene as toy
from fakes.scenes import build_plane_workspace

from colmask.dense.depth_filters import filter_depth
from colmask.dense.fusion import FusionOptions, fuse, reference_path
from colmask.dense.patchmatch.backend import write_stereo_configs
from colmask.dense.workspace import read_workspace
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array, write_array
from colmask.io.mask_files import colmap_mask_name, read_mask, write_mask
from colmask.io.openmvs import DepthData, read_dmap, write_dmap
from colmask.io.ply import read_points


def _spoil(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A copy of ``depth`` [H x W] with a block of +inf, one of NaN and one of -inf;
    returns it and the spoilt pixels."""
    h, w = depth.shape
    out = depth.copy()
    out[h // 4 : h // 4 + 6, w // 4 : w // 4 + 6] = np.inf
    out[h // 2 : h // 2 + 4, w // 2 : w // 2 + 4] = np.nan
    out[-3:, :5] = -np.inf
    return out, ~np.isfinite(out)


@pytest.fixture(scope="module")
def spoilt(tmp_path_factory):
    """Toy plane workspace with exact maps; view 0's depth holds +inf, NaN and -inf."""
    root = tmp_path_factory.mktemp("nonfinite") / "ws"
    gt = toy.build(root, size=(96, 72), n_views=4, box=False, occluder=False)
    bad = None
    for i, v in enumerate(gt["views"]):
        depth = v["depth"]
        if i == 0:
            depth, bad = _spoil(depth)
        write_array(depth_map_path(root, v["name"]), depth)
        write_array(normal_map_path(root, v["name"]), toy.ground_normals(v))
    write_stereo_configs(read_workspace(root), [v["name"] for v in gt["views"]])
    return root, gt, bad


def test_fusion_makes_no_point_of_a_non_finite_depth(spoilt, tmp_path):
    root, gt, bad = spoilt
    # every candidate kept: a non-finite depth reaching the candidates would be a point
    out = fuse(root, tmp_path / "cloud.ply",
               options=FusionOptions(min_consistent=0, dynamic=False, near_occluder=0))
    xyz = read_points(out)
    assert len(xyz) and np.isfinite(xyz).all()
    refs = np.load(reference_path(out))
    from_view0 = refs["image"] == 0
    xs, ys = refs["xy"][from_view0].T
    assert not bad[ys, xs].any()


def test_fusion_counts_only_finite_depths_as_candidates(spoilt, tmp_path):
    root, gt, bad = spoilt
    fuse(root, tmp_path / "cloud.ply")
    report = json.loads((tmp_path / "fuse_report.json").read_text())
    depth = read_array(depth_map_path(root, gt["views"][0]["name"]))
    assert np.isinf(depth).any() and np.isnan(depth).any()  # the map is read as written
    # view 0 is the first reference: nothing of it is used yet, every valid depth is a candidate
    assert report["per_image"][gt["views"][0]["name"]]["candidates"] == int(
        np.count_nonzero(~bad & (depth > 0)))


def test_colmap_filter_zeroes_non_finite_depths(tmp_path):
    scene = build_plane_workspace(tmp_path)
    name = scene.names[0]
    spoilt = {}
    for kind in ("geometric", "photometric"):
        path = depth_map_path(scene.workspace, name, kind)
        depth, bad = _spoil(read_array(path))
        write_array(path, depth)
        spoilt[kind] = bad
    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    valid = read_mask(scene.masks / colmap_mask_name(name))
    for kind, bad in spoilt.items():
        assert (bad & valid).any()  # some of them where the mask lets depths through
        d1 = read_array(depth_map_path(out, name, kind))
        n1 = read_array(normal_map_path(out, name, kind))
        assert np.isfinite(d1).all() and (d1[bad] == 0).all() and (n1[bad] == 0).all()
        d0 = read_array(depth_map_path(scene.workspace, name, kind))
        keep = valid & ~bad
        assert np.array_equal(d1[keep], d0[keep])  # the others pass as they were
    report = json.loads((out / "filter_report.json").read_text())
    assert report["non_finite_depths_zeroed"] == sum(int(b.sum()) for b in spoilt.values())


def test_openmvs_filter_zeroes_non_finite_depths(tmp_path):
    rng = np.random.default_rng(0)
    depth, bad = _spoil((1 + rng.random((24, 32))).astype(np.float32))
    data = DepthData(
        image_path="images/a.png", ids=[0, 1], image_size=(32, 24),
        K=np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]), R=np.eye(3), C=np.zeros(3),
        depth=depth, normal=rng.random((24, 32, 3)).astype(np.float32),
        confidence=rng.random((24, 32)).astype(np.float32), depth_range=(1.0, 2.0),
    )
    ws = tmp_path / "mvs"
    write_dmap(ws / "depth0000.dmap", data)
    write_mask(tmp_path / "masks" / "a.mask.png", np.ones((24, 32), bool))  # all valid
    out = filter_depth(ws, tmp_path / "masks", tmp_path / "out", fmt="openmvs")
    result = read_dmap(out / "depth0000.dmap")
    assert np.isfinite(result.depth).all() and (result.depth[bad] == 0).all()
    assert (result.confidence[bad] == 0).all() and (result.normal[bad] == 0).all()
    assert np.array_equal(result.depth[~bad], depth[~bad])
