"""Reading undistorted workspaces (text and binary models, rigs/frames), view selection, ranges."""

from __future__ import annotations

import numpy as np
import pytest
import toy_dense_scene as toy

from colmask.dense.views import ViewSelectionOptions, depth_range, rank_sources, require_points
from colmask.dense.workspace import read_workspace
from colmask.errors import ColmaskError


@pytest.fixture(scope="module")
def toy_ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("toyws")
    gt = toy.build(root, size=(64, 48), n_views=4)
    return root, gt


def test_text_model(toy_ws):
    root, gt = toy_ws
    ws = read_workspace(root)
    assert [v.name for v in ws.views] == [v["name"] for v in gt["views"]]
    v = ws.views[1]
    np.testing.assert_allclose(v.K, gt["K"], atol=1e-9)
    np.testing.assert_allclose(v.R, gt["views"][1]["R"], atol=1e-9)
    assert (v.width, v.height) == (64, 48) and len(v.point_ids) > 50
    assert len(ws.point_xyz) == 300


def test_view_selection_and_depth_range(toy_ws):
    root, gt = toy_ws
    ws = read_workspace(root)
    ranked = rank_sources(ws, ws.views[0], ViewSelectionOptions(max_candidates=2))
    assert len(ranked) == 2 and 0 not in [i for i, _ in ranked]
    assert ranked[0][1] >= ranked[1][1] > 0
    lo, hi = depth_range(ws, ws.views[0])
    truth = gt["views"][0]["depth"]
    assert lo < truth.min() and hi > truth.max() and lo > 0


def test_binary_model_with_rigs_and_frames(crane_small, tmp_path):
    out = toy.synth_workspace(crane_small, tmp_path / "dense")
    ws = read_workspace(out)
    assert len(ws.views) == len(list((crane_small / "images").iterdir()))
    assert all(v.K[0, 0] > 0 and v.width == ws.views[0].width for v in ws.views)
    assert len(rank_sources(ws, ws.views[3], ViewSelectionOptions())) >= 4
    require_points(ws)


def test_bad_workspaces(tmp_path):
    with pytest.raises(ColmaskError, match="not found"):
        read_workspace(tmp_path / "nope")
    (tmp_path / "images").mkdir()
    with pytest.raises(ColmaskError, match="no COLMAP model"):
        read_workspace(tmp_path)
    toy.build(tmp_path / "distorted", size=(32, 24), n_views=2)
    cams = tmp_path / "distorted" / "sparse" / "cameras.txt"
    cams.write_text("1 SIMPLE_RADIAL 32 24 28.8 15.5 11.5 0.01\n")
    with pytest.raises(ColmaskError, match="undistorted"):
        read_workspace(tmp_path / "distorted")


def test_no_points(tmp_path):
    toy.build(tmp_path, size=(32, 24), n_views=3, model_points=False)
    ws = read_workspace(tmp_path)
    with pytest.raises(ColmaskError, match="--depth-range"):
        require_points(ws)
    # sources still ranked from the poses alone
    assert len(rank_sources(ws, ws.views[0], ViewSelectionOptions())) == 2
