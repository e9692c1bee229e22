"""The native matching cost (``kernels/ncc.c``) against the PyTorch one, and its build."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import toy_dense_scene as toy

from colmask.cli import main
from colmask.dense.patchmatch.backend import PatchMatchBackend
from colmask.dense.patchmatch.estimator import PatchMatch, resolve_kernel
from colmask.dense.patchmatch.frames import FrameCache
from colmask.dense.patchmatch.frames import Reference as _Reference
from colmask.dense.patchmatch.kernels import native
from colmask.dense.patchmatch.options import PRESETS
from colmask.dense.validity import DenseMasks
from colmask.dense.views import ViewSelectionOptions, depth_range, rank_sources
from colmask.dense.workspace import read_workspace
from colmask.errors import ColmaskError

needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                              reason="needs a C compiler")


def _avx2_fma() -> bool:
    """This CPU has AVX2 and FMA (Linux; elsewhere: unknown, taken as no)."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return False
    return {"avx2", "fma"} <= flags


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    root = tmp_path_factory.mktemp("plane")
    gt = toy.build(root, size=(128, 96), n_views=4, box=False, occluder=True)
    return root, gt


@pytest.fixture
def fresh_library(monkeypatch, tmp_path):
    """An empty build cache and no loaded library; both restored afterwards."""
    monkeypatch.setenv("COLMASK_CACHE", str(tmp_path / "cache"))
    native._load.cache_clear()
    yield tmp_path / "cache"
    native._load.cache_clear()


def _hypotheses(plane, kernel, affine, geometric=False, sources=4):
    """PatchMatch with ``kernel`` set up on view 0 of the toy plane at full scale with its
    best ``sources``, 40 % of the pixels weak (with anchors), and 8 hypotheses per pixel: 4
    random, 4 near the true plane. The random streams are seeded alike for both kernels, so
    both see the same hypotheses."""
    root, gt = plane
    ws = read_workspace(root)
    view = ws.views[0]
    cache = FrameCache(ws, DenseMasks(ws, root / "masks", margin=0), torch.device("cpu"), 8)
    ranked = [i for i, _ in rank_sources(ws, view, ViewSelectionOptions())[:sources]]
    options = dataclasses.replace(PRESETS["paper"], affine_window=affine, kernel=kernel)
    pm = PatchMatch(options, "cpu")
    st = _Reference(cache.get(view, 1), depth_range(ws, view), torch.device("cpu"),
                    torch.Generator().manual_seed(0))
    depths = None
    if geometric:
        depths = [gt["views"][i]["depth"].astype(np.float32) for i in ranked]
    pm._setup_sources(st, [cache.get(ws.views[i], 1) for i in ranked], depths)
    st.weak = torch.rand(st.H * st.W, generator=torch.Generator().manual_seed(3)) < 0.4
    pm._find_anchors(st, 1)
    idx = st.valid.nonzero().squeeze(1)
    depth, normal = pm._random_hypotheses(st, idx, 8)
    truth = torch.as_tensor(gt["views"][0]["depth"], dtype=torch.float32).reshape(-1)[idx]
    noise = 1 + 0.01 * torch.randn(len(idx), 4, generator=torch.Generator().manual_seed(5))
    depth[:, 4:] = truth[:, None] * noise
    return pm, st, idx, depth, normal


def _textured(pm, st, idx):
    """[N] pixels whose centre window and every anchor window have a grey-level std above 1:
    on flatter windows NCC divides float32 rounding noise by a near-zero variance, so the
    two kernels' costs there differ by their order of operations."""
    std_ok = pm._window_stats(st, "centre")[2][idx] > 1
    anchor_var = pm._window_stats(st, "anchor")[2]
    a = st.anchors[idx]
    anchors_ok = ((a < 0) | (anchor_var[a.clamp_min(0)] > 1)).all(1)
    return std_ok & anchors_ok


def _both_costs(plane, **kwargs):
    """``_evaluate``'s cost [N x K] by each kernel, with the pixels both may be compared at."""
    pm_n, st_n, idx, depth, normal = _hypotheses(plane, "native", **kwargs)
    pm_t, st_t, _, _, _ = _hypotheses(plane, "torch", **kwargs)
    assert pm_n.native and not pm_t.native
    it = 1
    return (pm_n._evaluate(st_n, idx, depth, normal, it),
            pm_t._evaluate(st_t, idx, depth, normal, it), _textured(pm_n, st_n, idx))


@needs_cc
@pytest.mark.parametrize("affine", [True, False])
@pytest.mark.parametrize("geometric", [False, True])
def test_native_cost_of_one_view_is_the_torch_cost(plane, affine, geometric):
    """With one source the aggregate is that view's cost where Eq. 17 lets it count (+inf
    elsewhere): the same validity, and the same cost (with Eq. 19's anchors for the weak
    pixels, and the geometric term) to float32 rounding on textured windows."""
    cost_n, cost_t, textured = _both_costs(plane, affine=affine, geometric=geometric,
                                           sources=1)
    finite = torch.isfinite(cost_t)
    assert 0.5 < float(finite.float().mean()) < 1  # some hypotheses project outside or masked
    assert (torch.isfinite(cost_n) != finite).float().mean() < 1e-3  # rounding at half a pixel
    both = finite & torch.isfinite(cost_n) & textured[:, None]
    assert both.float().mean() > 0.3
    diff = (cost_n - cost_t)[both].abs()
    # a source window nearly flat under an extreme plane keeps NCC ill-conditioned even
    # where the reference window is textured: about 0.03 % of these costs
    assert float((diff < 2e-3).float().mean()) > 0.999
    assert float(diff.median()) < 1e-5 and float(diff.mean()) < 1e-3


@needs_cc
@pytest.mark.parametrize("geometric", [False, True])
def test_native_aggregated_cost_is_the_torch_cost(plane, geometric):
    """Over all sources, with ACMM's view selection: the kernels agree."""
    cost_n, cost_t, textured = _both_costs(plane, affine=True, geometric=geometric)
    finite = torch.isfinite(cost_t)
    assert (torch.isfinite(cost_n) != finite).float().mean() < 1e-3
    both = finite & torch.isfinite(cost_n) & textured[:, None]
    close = (cost_n - cost_t).abs() < 1e-3
    # a view at a mask edge that one kernel's rounding keeps and the other's drops moves
    # the aggregate; everywhere else the aggregated costs agree
    assert close[both].float().mean() > 0.995


@needs_cc
def test_native_and_torch_estimates_are_equally_accurate(plane):
    root, gt = plane
    truth = gt["views"][0]["depth"]
    ws = read_workspace(root)
    view = ws.views[0]
    results = {}
    for kernel in ("native", "torch"):
        options = dataclasses.replace(PRESETS["fast"], scales=(2, 1), kernel=kernel)
        cache = FrameCache(ws, DenseMasks(ws, root / "masks", margin=0), torch.device("cpu"), 8)
        sources = [i for i, _ in rank_sources(ws, view, ViewSelectionOptions())[:4]]
        frames = [cache.get(view, s) for s in options.scales]
        srcs = [[cache.get(ws.views[i], s) for s in options.scales] for i in sources]
        results[kernel] = PatchMatch(options, "cpu").estimate(frames, srcs,
                                                              depth_range(ws, view), seed=1)
    valid, error = {}, {}
    for kernel, res in results.items():
        ok = res.depth > 0
        valid[kernel] = ok.mean()
        error[kernel] = np.median(np.abs(res.depth[ok] - truth[ok]) / truth[ok])
    print(valid, error)
    assert min(valid.values()) > 0.6 and max(error.values()) < 0.02
    # not the same maps: costs that differ in float rounding break near-ties differently,
    # and propagation carries that on, as another seed would
    assert abs(valid["native"] - valid["torch"]) < 0.05


@needs_cc
def test_native_propagation_candidates_are_the_torch_ones(plane):
    """ACMM's candidates: the same neighbour per region (ties to the first, +inf outside the
    image and where a cost is +inf), met along the pixel's ray; the pixel's own plane where
    the chosen neighbour has no finite cost."""
    pm_n, st, idx, _, _ = _hypotheses(plane, "native", affine=True)
    pm_t = PatchMatch(dataclasses.replace(PRESETS["paper"], kernel="torch"), "cpu")
    gen = torch.Generator().manual_seed(7)
    every = torch.arange(st.H * st.W)
    depth, normal = pm_n._random_hypotheses(st, every, 1)
    st.depth, st.normal = depth[:, 0], normal[:, 0]
    cost = torch.rand(st.H * st.W, generator=gen).round(decimals=1)  # ties between neighbours
    cost[torch.rand(st.H * st.W, generator=gen) < 0.3] = math.inf
    st.cost = torch.where(st.valid, cost, torch.full_like(cost, math.inf))
    z_n, n_n = pm_n._propagation_candidates(st, idx)
    z_t, n_t = pm_t._propagation_candidates(st, idx)
    assert z_n.shape == z_t.shape == (len(idx), 8) and n_n.shape == n_t.shape
    assert torch.equal(n_n, n_t)  # the same neighbour (or the pixel itself) everywhere
    own = (n_t == st.normal[idx, None]).all(-1)
    assert 0.01 < float(own.float().mean()) < 0.5  # both branches are exercised
    # float rounding, amplified only where a plane meets the ray at a grazing angle: depths
    # far outside the range, which no view accepts
    plausible = (z_t > st.lo / 2) & (z_t < st.hi * 2)
    assert torch.allclose(z_n[plausible], z_t[plausible], rtol=1e-5, atol=0)
    assert float(((z_n - z_t).abs() > 1e-5 * z_t.abs()).float().mean()) < 1e-3


@needs_cc
@pytest.mark.parametrize("which", ["centre", "anchor"])
def test_native_window_stats_are_the_torch_ones(plane, which):
    """The reference windows' bilateral weights, centred samples and variance for every
    pixel, clamped at the border: the same to float32 rounding."""
    pm_n, st_n, _, _, _ = _hypotheses(plane, "native", affine=True)
    pm_t, st_t, _, _, _ = _hypotheses(plane, "torch", affine=True)
    for native_t, torch_t in zip(pm_n._window_stats(st_n, which),
                                 pm_t._window_stats(st_t, which), strict=True):
        assert native_t.shape == torch_t.shape
        assert torch.allclose(native_t, torch_t, rtol=1e-4, atol=1e-4)
    w = pm_n._window_stats(st_n, which)[0]
    assert torch.allclose(w.sum(0), torch.ones(st_n.H * st_n.W), atol=1e-5)
    assert float(w.std(0).mean()) > 1e-3  # the weights vary: the bilateral term is there


@needs_cc
def test_each_source_pixel_holds_its_2x2_neighbourhood():
    """A source's 64-bit words: the pixel, its right, lower and lower-right neighbours as
    grey levels times 256, low to high, the last column and row repeated; grey levels in
    sixteenths are kept exactly, others rounded half to even."""
    rng = np.random.default_rng(3)
    gray = rng.integers(0, 255 * 16, (7, 5)).astype(np.float32) / 16
    gray[0, 0], gray[0, 1], gray[1, 0] = 0.5 / 256, 1.5 / 256, 255.0
    q = native.quad_image(torch.from_numpy(gray))
    lanes = [(q >> np.uint64(16 * i)) & np.uint64(0xFFFF) for i in range(4)]
    padded = np.rint(np.pad(gray * 256, ((0, 1), (0, 1)), mode="edge"))
    for lane, (dy, dx) in zip(lanes, [(0, 0), (0, 1), (1, 0), (1, 1)], strict=True):
        assert np.array_equal(lane, padded[dy:dy + 7, dx:dx + 5])
    assert (lanes[0][0, 0], lanes[0][0, 1], lanes[0][1, 0]) == (0, 2, 65280)


@needs_cc
def test_library_is_built_once_into_the_cache(fresh_library):
    lib = native.build()
    assert native.vectorised() == _avx2_fma()  # -march=native took the CPU's AVX2
    assert lib.parent == fresh_library and lib.is_file()
    built = lib.stat().st_mtime_ns
    assert native.build() == lib and lib.stat().st_mtime_ns == built  # not rebuilt
    assert [p.name for p in fresh_library.iterdir()] == [lib.name]  # no temporary left
    assert native.available()


def test_no_compiler_falls_back_to_torch_with_a_warning(fresh_library, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.warns(UserWarning, match="no C compiler.*PyTorch"):
        assert resolve_kernel("auto", torch.device("cpu")) == "torch"
    with pytest.raises(native.NativeUnavailable, match="/nonexistent/cc"):
        resolve_kernel("native", torch.device("cpu"))
    assert resolve_kernel("torch", torch.device("cpu")) == "torch"


@needs_cc
def test_a_compiler_without_march_native_gets_the_portable_build(plane, fresh_library,
                                                                 monkeypatch, tmp_path):
    picky = tmp_path / "picky-cc"
    picky.write_text('#!/bin/sh\nfor a in "$@"; do [ "$a" = -march=native ] && exit 1; done\n'
                     f'exec {shutil.which(os.environ.get("CC", "cc"))} "$@"\n')
    picky.chmod(0o755)
    monkeypatch.setenv("CC", str(picky))
    native.load()
    assert len(list(fresh_library.glob("*.so"))) == 1
    assert not native.vectorised()
    # no faster than PyTorch without the AVX2 path: auto takes PyTorch, native is kept
    assert resolve_kernel("auto", torch.device("cpu")) == "torch"
    assert resolve_kernel("native", torch.device("cpu")) == "native"
    # the portable loops compute the same cost
    cost_n, cost_t, textured = _both_costs(plane, affine=True, geometric=False, sources=1)
    both = torch.isfinite(cost_n) & torch.isfinite(cost_t) & textured[:, None]
    assert float(((cost_n - cost_t)[both].abs() < 2e-3).float().mean()) > 0.999


def test_a_failing_build_is_reported(fresh_library, monkeypatch):
    monkeypatch.setenv("CC", shutil.which("false") or "false")
    with pytest.raises(native.NativeUnavailable, match="could not build ncc.c"):
        native.load()
    assert not any(fresh_library.glob("*.so"))


@needs_cc
def test_an_unwritable_cache_is_named(fresh_library, monkeypatch, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("COLMASK_CACHE", str(blocker / "cache"))
    with pytest.raises(native.NativeUnavailable, match="a-file.*COLMASK_CACHE"):
        native.load()


def test_native_needs_the_cpu():
    with pytest.raises(native.NativeUnavailable, match="CPU"):
        resolve_kernel("native", torch.device("meta"))
    assert resolve_kernel("auto", torch.device("meta")) == "torch"
    with pytest.raises(ValueError, match="valid: auto, native, torch"):
        resolve_kernel("fortran", torch.device("cpu"))


def test_backend_refuses_an_unknown_kernel(capsys):
    with pytest.raises(ColmaskError, match="--kernel"):
        PatchMatchBackend(kernel="fortran")
    with pytest.raises(SystemExit):
        main(["mvs", "ws", "--kernel", "fortran"])
    assert "--kernel" in capsys.readouterr().err


@needs_cc
@pytest.mark.parametrize("kernel", ["native", "torch"])
def test_the_report_names_the_kernel_used(plane, tmp_path, kernel):
    root, _ = plane
    work = tmp_path / "ws"
    shutil.copytree(root, work)
    quick = dataclasses.replace(PRESETS["fast"], scales=(2, 1), iterations=(1, 1))
    PatchMatchBackend(options=quick, threads=1, kernel=kernel).run(work, work / "masks")
    report = json.loads((work / "mvs_report.json").read_text())
    assert report["kernel"] == kernel and report["options"]["kernel"] == kernel
