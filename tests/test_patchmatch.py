"""The built-in masked PatchMatch: geometry, mask constraints, depth accuracy on a toy scene."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import toy_dense_scene as toy

from colmask.cli import main
from colmask.dense import run
from colmask.dense.patchmatch.backend import PatchMatchBackend
from colmask.dense.patchmatch.estimator import PatchMatch, smooth_normals
from colmask.dense.patchmatch.frames import Frame, FrameCache
from colmask.dense.patchmatch.frames import Reference as _Reference
from colmask.dense.patchmatch.kernels.base import _propagation_regions, window_offsets
from colmask.dense.patchmatch.kernels.torch import _compiled, affine_grid, ncc_cost
from colmask.dense.patchmatch.maps import read_result
from colmask.dense.patchmatch.options import PRESETS
from colmask.dense.validity import MASK_MARGIN, DenseMasks
from colmask.dense.views import ViewSelectionOptions, depth_range, rank_sources
from colmask.dense.workspace import read_workspace
from colmask.errors import ColmaskError
from colmask.io.depth_maps import depth_map_path, read_array
from colmask.reports.timing import peak_rss_mib

#: small and quick, but every stage present (two scales, deformable, geometric pass)
QUICK = dataclasses.replace(
    PRESETS["fast"], scales=(2, 1), iterations=(2, 1), geometric_iterations=1
)


def _masks(ws, root):
    """The toy scene's masks as drawn (no margin): these tests check the constraints exactly."""
    return DenseMasks(ws, root / "masks", margin=0)


def test_presets_follow_table_a1():
    paper = PRESETS["paper"]
    assert paper.scales == (2, 1) and paper.iterations == (3, 3)
    assert paper.num_sources == 4 and paper.max_candidates == 32
    assert (paper.sigma_spatial, paper.sigma_color) == (5.0, 3.0)
    assert paper.depth_range_scale == (0.6, 1.2)
    offsets = window_offsets(paper.window_radius, paper.window_step)
    assert sorted(set(offsets[:, 0].tolist())) == [-5, -3, -1, 1, 3, 5] and len(offsets) == 36
    anchor = window_offsets(paper.anchor_radius, paper.anchor_step)
    assert sorted(set(anchor[:, 0].tolist())) == [-5, 0, 5] and len(anchor) == 9
    assert len(window_offsets(5, 2, sparse=True)) == 18


def test_propagation_draws_from_the_other_colour():
    regions = _propagation_regions(PRESETS["paper"].far_lines)
    assert len(regions) == 8
    for region in regions:
        assert np.all((np.abs(region).sum(1) % 2) == 1)  # odd offset: other checkerboard colour


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    root = tmp_path_factory.mktemp("plane")
    gt = toy.build(root, size=(128, 96), n_views=4, box=False, occluder=True)
    return root, gt


def _estimate(root, view_index, options, masks=True):
    ws = read_workspace(root)
    view = ws.views[view_index]
    cache = FrameCache(ws, _masks(ws, root) if masks else None, torch.device("cpu"), 8)
    sources = [i for i, _ in rank_sources(ws, view, ViewSelectionOptions())[: options.num_sources]]
    pm = PatchMatch(options, "cpu")
    frames = [cache.get(view, s) for s in options.scales]
    srcs = [[cache.get(ws.views[i], s) for s in options.scales] for i in sources]
    return pm.estimate(frames, srcs, depth_range(ws, view), seed=1), ws, view


def test_depth_on_a_textured_plane_is_accurate(plane):
    root, gt = plane
    # QUICK's (2, 1) iterations leave the median at 1.4-2.4 % over seeds 0-7, too close to
    # the bound for float rounding on another CPU; fast's (3, 2) converge to 0.5-0.9 %
    res, _, _ = _estimate(root, 0, dataclasses.replace(QUICK, iterations=(3, 2)))
    truth = gt["views"][0]["depth"]
    ok = res.depth > 0
    assert ok.mean() > 0.6
    rel = np.abs(res.depth[ok] - truth[ok]) / truth[ok]
    assert np.median(rel) < 0.02  # random hypotheses would be ~30 % off
    # normals face the camera: n . K^-1 p < 0
    ys, xs = np.nonzero(ok)
    rays = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(gt["K"]).T
    assert np.all(np.sum(res.normal[ok] * rays, 1) < 0)


def test_masks_with_an_occluder_take_the_stricter_cost_cut(plane, tmp_path):
    """occluder_max_cost replaces max_cost in every image once any mask marks an occluder
    (their missed parts pass a loose cut); masks with none keep max_cost. mvs_report's
    cost_cut says which and why."""
    root, gt = plane
    options = dataclasses.replace(QUICK, max_cost=2.0, occluder_max_cost=0.0)
    name = gt["views"][0]["name"]
    results = {}
    for case in ("occluder", "none"):
        work = tmp_path / case
        shutil.copytree(root, work, ignore=shutil.ignore_patterns("stereo"))
        if case == "none":  # every mask valid everywhere: no occluder
            for mask in (work / "masks").iterdir():
                toy.cv2.imwrite(str(mask), np.full((96, 128), 255, np.uint8))
        PatchMatchBackend(options=options, threads=1).run(work, work / "masks")
        report = json.loads((work / "mvs_report.json").read_text())
        results[case] = report["cost_cut"], read_array(depth_map_path(work, name))
    (cut, depth), (free_cut, free_depth) = results["occluder"], results["none"]
    assert cut["max_cost"] == 0.0 and "mark occluders" in cut["why"]
    assert np.count_nonzero(depth) == 0
    assert free_cut == {"max_cost": 2.0, "why": "no mask marks an occluder"}
    assert (free_depth > 0).mean() > 0.9
    with pytest.raises(ValueError, match="unknown depth_sampling 'disparity'"):
        PatchMatch(dataclasses.replace(QUICK, depth_sampling="disparity"))


def test_inverse_depth_sampling_draws_uniform_disparities():
    """depth_sampling="inverse": random hypotheses are uniform in 1 / depth over the range
    (as many near as far over a wide range); "depth": uniform in depth."""
    frame = Frame(gray=torch.zeros(32, 32), valid=torch.ones(32, 32, dtype=torch.bool),
                  K=np.array([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]]), R=np.eye(3),
                  t=np.zeros(3))
    for sampling, transform in (("inverse", lambda z: 1 / z), ("depth", lambda z: z)):
        pm = PatchMatch(dataclasses.replace(QUICK, depth_sampling=sampling), "cpu")
        st = _Reference(frame, (1.0, 100.0), "cpu")
        idx = torch.arange(st.H * st.W)
        depth, _ = pm._random_hypotheses(st, idx, 8)
        assert depth.min() >= 1.0 and depth.max() <= 100.0
        u = (transform(depth) - transform(torch.tensor(1.0))) / (
            transform(torch.tensor(100.0)) - transform(torch.tensor(1.0)))
        counts = torch.histc(u.flatten(), bins=4, min=0, max=1)
        assert counts.min() > 0.2 * u.numel(), (sampling, counts)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))


def test_smoothed_normals_are_nearer_the_plane(plane):
    """The written normals average depth-similar neighbours: on the toy ground plane they
    are nearer its true normal than the planes' own, at the same depths."""
    root, gt = plane
    options = dataclasses.replace(QUICK, iterations=(3, 2))
    own, _, _ = _estimate(root, 0, dataclasses.replace(options, normal_smoothing=0))
    smoothed, _, _ = _estimate(root, 0, options)
    assert np.array_equal(own.depth, smoothed.depth)
    ok = own.depth > 0
    truth = toy.ground_normals(gt["views"][0])[ok]
    before = np.median(_angle_deg(own.normal[ok], truth))
    after = np.median(_angle_deg(smoothed.normal[ok], truth))
    assert after < 0.7 * before


def test_smoothing_keeps_surfaces_apart():
    """A neighbour counts only within 1 % of the pixel's depth: the normals on either side
    of a depth step, and a thin strip in front of the ground, stay their own; pixels
    without depth keep theirs."""
    gen = torch.Generator().manual_seed(0)
    depth = torch.full((40, 40), 10.0)
    depth[:, 20:] = 12.0  # a step
    depth[10, :] = 5.0  # a cable-like strip in front
    depth[30:, 30:] = 0.0  # no depth
    left, right, strip = (F.normalize(torch.tensor(v), dim=0) for v in
                          ([0.0, 0.3, -1.0], [0.3, 0.0, -1.0], [0.0, 0.0, -1.0]))
    normal = torch.empty(40, 40, 3)
    normal[:, :20], normal[:, 20:], normal[10] = left, right, strip
    noisy = F.normalize(normal + 0.05 * torch.randn(40, 40, 3, generator=gen), dim=-1)
    noisy[30:, 30:] = 0.0
    out = smooth_normals(depth, noisy, 4, 0.01)
    for region, truth in ((np.s_[20:, :20], left), (np.s_[:10, 20:], right), (np.s_[10], strip)):
        err_in = _angle_deg(noisy[region].numpy(), truth.numpy())
        err_out = _angle_deg(out[region].numpy(), truth.numpy())
        # the surfaces' normals are 17-24 deg apart: a blend would be 8 deg or more off
        assert err_out.max() < 5 and err_out.mean() < 0.5 * err_in.mean()
    assert torch.equal(out[30:, 30:], noisy[30:, 30:])


def test_masked_reference_pixels_get_no_depth(plane):
    root, gt = plane
    res, _, _ = _estimate(root, 1, QUICK)
    occ = gt["views"][1]["occ"]
    assert occ.any() and np.all(res.depth[occ] == 0)
    unmasked, _, _ = _estimate(root, 1, QUICK, masks=False)
    assert np.count_nonzero(unmasked.depth[occ]) > 0.3 * occ.sum()


def test_hypothesis_without_valid_source_is_rejected(plane, tmp_path):
    """Eq. 17: every source masked out entirely -> no hypothesis survives, no depth anywhere."""
    import shutil

    root, _ = plane
    work = tmp_path / "ws"
    shutil.copytree(root, work)
    names = [v.name for v in read_workspace(work).views]
    for name in names[1:]:
        toy.cv2.imwrite(str(work / "masks" / f"{name}.png"), np.zeros((96, 128), np.uint8))
    res, _, _ = _estimate(work, 0, QUICK)
    assert np.count_nonzero(res.depth) == 0


def test_anchors_are_strong_and_mask_valid(plane):
    root, _ = plane
    ws = read_workspace(root)
    cache = FrameCache(ws, _masks(ws, root), torch.device("cpu"), 4)
    frame = cache.get(ws.views[1], 1)
    st = _Reference(frame, (3.0, 9.0), torch.device("cpu"))
    gen = torch.Generator().manual_seed(0)
    st.weak = torch.rand(st.H * st.W, generator=gen) < 0.5
    pm = PatchMatch(PRESETS["paper"], "cpu")
    st.gen = gen
    pm._find_anchors(st, 1)
    anchors = st.anchors[st.weak & st.valid]
    used = anchors[anchors >= 0]
    assert len(used) > 0
    assert bool(st.valid[used].all()) and not bool(st.weak[used].any())
    assert bool((st.anchors[~st.weak] == -1).all())  # strong pixels have none


def _ground_plane_warps(root, gt):
    """Source coordinates (px) of every paper-window sample of view 0's valid pixels under
    the true ground plane, by the exact homography and by ``affine_grid``: [V x S x N x 2]."""
    ws = read_workspace(root)
    cache = FrameCache(ws, _masks(ws, root), torch.device("cpu"), 8)
    view = ws.views[0]
    sources = [i for i, _ in rank_sources(ws, view, ViewSelectionOptions())[:4]]
    pm = PatchMatch(PRESETS["paper"], "cpu")
    st = _Reference(cache.get(view, 1), depth_range(ws, view), torch.device("cpu"))
    pm._setup_sources(st, [cache.get(ws.views[i], 1) for i in sources], None)
    idx = st.valid.nonzero().squeeze(1)
    depth = torch.as_tensor(gt["views"][0]["depth"], dtype=torch.float32).reshape(-1)[idx, None]
    up = torch.as_tensor(view.R, dtype=torch.float32) @ torch.tensor([0.0, 0.0, 1.0])
    normal = (up if float(up @ st.rays[idx[0]]) < 0 else -up).expand(len(idx), 1, 3)
    mK = (normal / (-depth * (normal * st.rays[idx, None]).sum(-1))[..., None]) @ st.K_inv
    px, py = st.x[idx].float(), st.y[idx].float()
    pix = torch.stack([px, py, torch.ones_like(px)], 1)
    offsets = pm.kernel.window.float()
    q = torch.stack([px + offsets[:, :1], py + offsets[:, 1:], torch.ones(len(offsets), len(idx))],
                    -1)  # [S x N x 3]
    exact, affine = [], []
    for A, b, src in zip(st.A, st.b, st.srcs, strict=True):
        H = (A - b[:, None] * mK[..., None, :])[:, 0]  # [N x 3 x 3]
        num = torch.einsum("nij,snj->sni", H, q)
        to_px = torch.tensor([(src.shape[1] - 1) / 2, (src.shape[0] - 1) / 2])
        exact.append(num[..., :2] / num[..., 2:] * to_px)
        cols = [A[:, j] - b * mK[..., j, None] for j in (0, 1)]
        num_c = (pix @ A.T)[:, None, :] + b / depth[..., None]
        cols, num_c = [col.transpose(0, 1) for col in cols], num_c.transpose(0, 1)[None]
        affine.append(affine_grid(*cols, num_c, pm.kernel.window_basis)[0] * to_px)
    return torch.stack(exact), torch.stack(affine)


def test_affine_warp_matches_the_exact_homography(plane):
    """``affine_window`` expands the homography to first order about each window centre: exact
    there, within a fraction of a pixel at the window corners even on these small, oblique
    toy views (on crane-easy's downward views: 4e-5 px median, docs/dense.md)."""
    root, gt = plane
    exact, affine = _ground_plane_warps(root, gt)
    centre = (PatchMatch(PRESETS["paper"]).kernel.window.abs().sum(1) == 2).nonzero()  # (+-1, +-1)
    err = (exact - affine).norm(dim=-1)  # [V x S x N] px
    assert float(err[:, centre].max()) < 0.02
    assert float(err.median()) < 0.05 and float(err.max()) < 0.3


def test_affine_and_exact_warps_reach_the_same_depth(plane):
    root, gt = plane
    truth = gt["views"][0]["depth"]
    for affine in (False, True):
        res, _, _ = _estimate(root, 0, dataclasses.replace(QUICK, affine_window=affine))
        ok = res.depth > 0
        assert ok.mean() > 0.6
        assert np.median(np.abs(res.depth[ok] - truth[ok]) / truth[ok]) < 0.03


def test_a_failing_compiler_falls_back_to_the_eager_cost(plane, monkeypatch):
    root, _ = plane

    def broken(fn, **kwargs):
        def call(*args):
            raise RuntimeError("no C++ compiler")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    with pytest.warns(UserWarning, match="torch.compile failed.*no C.. compiler"):
        fallen = _estimate(root, 0, dataclasses.replace(QUICK, compile=True))[0]
    eager = _estimate(root, 0, dataclasses.replace(QUICK, kernel="torch"))[0]
    assert np.array_equal(fallen.depth, eager.depth)


@pytest.mark.slow
@pytest.mark.skipif(not (shutil.which("g++") or shutil.which("c++")), reason="needs a C++ compiler")
def test_compiled_cost_matches_eager(plane):
    """The torch.compile'd NCC and affine grid compute what the eager functions do."""
    gen = torch.Generator().manual_seed(0)
    n, k, s = 500, 6, 18
    w = torch.rand(n, s, generator=gen)
    w = w / w.sum(1, keepdim=True)
    r = torch.rand(n, s, generator=gen) * 255
    r_c = r - (w * r).sum(1, keepdim=True)
    samples = r.T[:, None] + 20 * torch.randn(s, k, n, generator=gen)  # [S x K x N]
    args = (w.T.contiguous(), (w * r_c).T.contiguous(), (w * r_c * r_c).sum(1), samples)
    assert torch.allclose(_compiled(ncc_cost)(*args), ncc_cost(*args), atol=1e-4)
    cols = [torch.randn(k, n, 3, generator=gen) for _ in range(2)]
    num = torch.randn(2, k, n, 3, generator=gen) + torch.tensor([0.0, 0.0, 3.0])
    basis = PatchMatch(PRESETS["fast"]).kernel.window_basis
    grid = (*cols, num, basis)
    assert torch.allclose(_compiled(affine_grid)(*grid), affine_grid(*grid), atol=1e-5)


@pytest.fixture(scope="module")
def mvs_done(plane, tmp_path_factory):
    import shutil

    root, gt = plane
    work = tmp_path_factory.mktemp("mvs") / "ws"
    shutil.copytree(root, work)
    PatchMatchBackend(options=QUICK, threads=1).run(work, work / "masks")
    return work, gt


def test_backend_writes_colmap_maps_and_report(mvs_done):
    work, gt = mvs_done
    report = json.loads((work / "mvs_report.json").read_text())
    for key in ("images", "seconds", "points", "peak_rss_mib", "skipped"):
        assert key in report
    assert report["images"] == 4 and report["points"] > 0
    assert report["mask_margin"] == MASK_MARGIN and report["mask_margin_px"] == {"128x96": 1}
    ws = read_workspace(work)
    grown = DenseMasks(ws, work / "masks")
    for view, v in zip(ws.views, gt["views"], strict=True):
        depth = read_array(depth_map_path(work, v["name"]))
        assert depth.shape == (96, 128) and np.all(depth[v["occ"]] == 0)
        band = ~grown.valid(view) & ~v["occ"]  # textured ground beside the bar: no depth either
        assert band.sum() > 0 and np.all(depth[band] == 0)
        res = read_result(work, v["name"], "geometric")
        assert res.normal.shape == (96, 128, 3)
        assert (work / "stereo" / "confidence_maps" / f"{v['name']}.geometric.bin").is_file()
    assert (work / "stereo" / "fusion.cfg").read_text().split() == [v["name"] for v in gt["views"]]


def test_rerun_skips_complete_images(mvs_done):
    work, gt = mvs_done
    path = depth_map_path(work, gt["views"][0]["name"])
    before = path.stat().st_mtime_ns
    PatchMatchBackend(options=QUICK, threads=1).run(work, work / "masks")
    assert path.stat().st_mtime_ns == before
    with pytest.raises(ColmaskError, match="--preset 'default' -> 'fast'"):  # no mixed maps
        run(work, work / "masks", preset="fast")
    assert path.stat().st_mtime_ns == before


def _without_maps(work: Path, copy: Path) -> Path:
    """A copy of the finished workspace ``work`` without its depth and normal maps."""
    shutil.copytree(work, copy)
    shutil.rmtree(copy / "stereo")
    return copy


def test_parallel_jobs_write_the_same_maps(mvs_done, tmp_path):
    """Views matched two at a time (each seeded by its own index) give the one-job maps."""
    work, gt = mvs_done
    copy = _without_maps(work, tmp_path / "ws")
    PatchMatchBackend(options=QUICK, jobs=2).run(copy, copy / "masks")
    report = json.loads((copy / "mvs_report.json").read_text())
    assert report["jobs"] == 2 and report["threads"] == 1
    # the job processes' memory is counted: each holds its own torch beside this process
    assert report["peak_rss_mib"] > peak_rss_mib() + 150
    assert sorted(report["per_image"]) == sorted(v["name"] for v in gt["views"])
    for v in gt["views"]:
        for kind in ("photometric", "geometric"):
            one = read_result(work, v["name"], kind)
            two = read_result(copy, v["name"], kind)
            assert np.array_equal(one.depth, two.depth) and np.array_equal(one.cost, two.cost)


def test_another_seed_gives_other_maps_of_the_same_quality(mvs_done, tmp_path):
    """``--seed`` moves every image's random stream: other maps, equally good ones."""
    work, gt = mvs_done
    copy = _without_maps(work, tmp_path / "ws")
    PatchMatchBackend(options=QUICK, seed=7).run(copy, copy / "masks")
    assert json.loads((copy / "mvs_report.json").read_text())["options"]["seed"] == 7
    name = gt["views"][0]["name"]
    one, other = read_result(work, name, "geometric"), read_result(copy, name, "geometric")
    assert not np.array_equal(one.depth, other.depth)
    both = (one.depth > 0) & (other.depth > 0)
    assert both.mean() > 0.5
    assert np.median(np.abs(one.depth[both] / other.depth[both] - 1)) < 0.01


def test_normal_smoothing_zero_writes_the_planes_own_normals(mvs_done, tmp_path, capsys):
    """``--normal-smoothing 0``: the same photometric depths, the planes' own (other) normals
    (the geometric pass then starts from other normals)."""
    work, gt = mvs_done
    copy = _without_maps(work, tmp_path / "ws")
    PatchMatchBackend(options=QUICK, threads=1, normal_smoothing=0).run(copy, copy / "masks")
    assert json.loads((copy / "mvs_report.json").read_text())["options"]["normal_smoothing"] == 0
    name = gt["views"][0]["name"]
    smoothed, own = read_result(work, name, "photometric"), read_result(copy, name, "photometric")
    assert np.array_equal(smoothed.depth, own.depth)
    assert not np.allclose(smoothed.normal, own.normal, atol=1e-3)
    assert main(["mvs", str(copy), "--normal-smoothing", "-1"]) == 2
    assert "--normal-smoothing" in capsys.readouterr().err


def test_bad_job_counts_are_refused():
    with pytest.raises(ColmaskError, match="--jobs"):
        PatchMatchBackend(jobs=0)
    with pytest.raises(ColmaskError, match="--compile"):
        PatchMatchBackend(jobs=2, compile=True)


def test_busy_cores_sees_a_spinning_process():
    import subprocess
    import sys
    import time

    from colmask.dense.patchmatch.jobs import busy_cores

    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        assert busy_cores() >= 1
    finally:
        spinner.kill()
        spinner.wait()


def test_parallelism_follows_cores_and_load(monkeypatch):
    import colmask.dense.patchmatch.backend as builtin

    cpu = torch.device("cpu")
    monkeypatch.setattr(builtin, "cpu_cores", lambda: 2)
    monkeypatch.setattr(builtin, "busy_cores", lambda: 0.0)
    assert PatchMatchBackend()._parallelism(cpu) == (2, 1)
    assert PatchMatchBackend(threads=2)._parallelism(cpu) == (1, 2)
    assert PatchMatchBackend(jobs=3)._parallelism(cpu) == (3, 1)
    assert PatchMatchBackend(compile=True)._parallelism(cpu) == (1, None)
    monkeypatch.setattr(builtin, "busy_cores", lambda: 2.0)
    with pytest.warns(UserWarning, match="other tasks"):
        assert PatchMatchBackend()._parallelism(cpu) == (1, 1)
    assert PatchMatchBackend(jobs=2)._parallelism(cpu) == (2, 1)  # asked for: no override


@pytest.mark.parametrize("jobs", [1, 2])  # 2: raised in a job process, reported here
def test_corrupt_existing_map_is_named(mvs_done, tmp_path, jobs):
    import shutil

    work, gt = mvs_done
    copy = tmp_path / "ws"
    shutil.copytree(work, copy)
    name = gt["views"][2]["name"]
    depth_map_path(copy, name, "photometric").write_bytes(b"12&7&1&garbage")
    depth_map_path(copy, name, "geometric").unlink()
    with pytest.raises(ColmaskError, match=name):
        PatchMatchBackend(options=QUICK, jobs=jobs).run(copy, copy / "masks")


def test_no_sparse_points_suggests_depth_range(tmp_path, capsys):
    toy.build(tmp_path, size=(64, 48), n_views=3, model_points=False)
    assert main(["mvs", str(tmp_path)]) == 2
    assert "--depth-range" in capsys.readouterr().err


def test_mask_of_wrong_size_is_an_error(tmp_path, capsys):
    toy.build(tmp_path, size=(64, 48), n_views=3)
    toy.cv2.imwrite(str(tmp_path / "masks" / "view_01.png.png"), np.full((40, 60), 255, np.uint8))
    assert main(["mvs", str(tmp_path), "--masks", str(tmp_path / "masks")]) == 2
    err = capsys.readouterr().err
    assert "view_01.png.png" in err and "undistorted" in err


def test_image_without_source_is_skipped_and_listed(tmp_path):
    toy.build(tmp_path, size=(64, 48), n_views=3)
    # a fourth image that observes no sparse point: no source view can be ranked for it
    images = (tmp_path / "sparse" / "images.txt").read_text()
    images += "4 1 0 0 0 0 0 6 1 view_00.png\n\n"
    (tmp_path / "sparse" / "images.txt").write_text(
        images.replace("view_00.png\n\n", "lonely.png\n\n")
    )
    import shutil

    shutil.copy(tmp_path / "images" / "view_00.png", tmp_path / "images" / "lonely.png")
    options = dataclasses.replace(QUICK, iterations=(1, 1))
    PatchMatchBackend(options=options, threads=1).run(tmp_path)
    report = json.loads((tmp_path / "mvs_report.json").read_text())
    assert [s["name"] for s in report["skipped"]] == ["lonely.png"]
    assert report["images"] == 3
    assert not depth_map_path(tmp_path, "lonely.png").exists()


def test_unknown_device_and_missing_cuda(tmp_path):
    with pytest.raises(ColmaskError):
        PatchMatchBackend(preset="nope")
    if not torch.cuda.is_available():
        with pytest.raises(ColmaskError, match="CUDA"):
            PatchMatchBackend(device="cuda").run(tmp_path)


@pytest.mark.gpu
def test_cuda_matches_cpu(plane):
    root, _ = plane
    ws = read_workspace(root)
    view = ws.views[0]
    out = {}
    for device in ("cpu", "cuda"):
        cache = FrameCache(ws, _masks(ws, root), torch.device(device), 8)
        sources = [i for i, _ in rank_sources(ws, view, ViewSelectionOptions())[:4]]
        pm = PatchMatch(QUICK, device)
        frames = [cache.get(view, s) for s in QUICK.scales]
        srcs = [[cache.get(ws.views[i], s) for s in QUICK.scales] for i in sources]
        out[device] = pm.estimate(frames, srcs, depth_range(ws, view), seed=1).depth
    both = (out["cpu"] > 0) & (out["cuda"] > 0)
    assert both.mean() > 0.5
    assert np.median(np.abs(out["cpu"][both] - out["cuda"][both]) / out["cpu"][both]) < 0.02
