"""Mask-consistent depth-map fusion (paper section 3.4.3, Eqs. 20-21; APD-MVS's fusion).

Each reference pixel with a depth is back-projected; a source view supports
it only if the projection lands on a mask-valid source pixel (Eq. 21) and
the source depth, projected back, agrees: reprojection < 2 px, relative depth
< 0.01, normal angle < 10 deg (Eq. 20, Table A1). A point is kept with at
least one supporting source and APD's dynamic consistency
``sum exp(-(reproj + 200 reldepth + 10 angle)) > f * n_consistent``: Table A1's
f = 0.45 for weak reference pixels, 0.30 otherwise, always in the ``paper``
preset and by default where a survey of the maps finds redundant views (a
consistent candidate has on average at least 4.7 consistent sources: a video
sequence such as the crane's); where few views agree (a photo set) the default
relaxes f to 0.15 / 0.10 (docs/dense.md, "Which thresholds the default
applies"). Kept points mark their
supporting source pixels used, so one surface patch is fused once. Masked
pixels are pre-marked used, as COLMAP's fusion does, so they never act as
reference either. A point's colour is the mean over the reference and its
supporting source pixels (APD-MVS); its position and normal are the
reference pixel's (APD-MVS), or with ``average`` the mean over the same
pixels (ACMM's fusion; docs/dense.md, "Averaged points").

A depth is valid where it is finite and > 0: NaN and +inf depths (a map is
data, read bit for bit) are neither reference nor support.

Beside the PLY, ``<cloud>.ref.npz`` records each point's reference pixel
(``image`` index into ``names``, ``xy`` at depth-map resolution, ``map_size``
and ``image_size`` per image as (w, h)): which image pixel a point came
from, so that ``colmask eval dense --masks`` can count the points fused from
occluder pixels.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colmask.dense.speckles import speckles
from colmask.dense.validity import MASK_MARGIN, DenseMasks
from colmask.dense.views import ViewSelectionOptions, rank_sources
from colmask.dense.workspace import View, read_workspace
from colmask.errors import ColmaskError
from colmask.files import atomic_path, refuse_existing_file, write_json
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array
from colmask.io.ply import write_ply
from colmask.progress import progress
from colmask.reports.timing import StageTimer, peak_rss_mib


@dataclass(frozen=True, kw_only=True)
class FusionOptions:
    max_reproj_error: float = 2.0  # px, tau_r (Table A1)
    max_depth_error: float = 0.01  # relative, tau_d (Table A1)
    max_normal_error_deg: float = 10.0  # deg, tau_n (Table A1)
    min_consistent: int = 1  # supporting source views (Table A1: at least one)
    # APD's dynamic-consistency test: the mean over the consistent sources of
    # exp(-(reproj + 200 reldepth + 10 angle)) must exceed a threshold (strong / weak pixels)
    dynamic_strong: float = 0.30  # Table A1
    dynamic_weak: float = 0.45  # Table A1
    # True: Table A1's thresholds always; False: no dynamic test; None: decided from the
    # maps (choose_dynamic; docs/dense.md, "Which thresholds the default applies")
    dynamic: bool | None = None
    # the data-driven choice: Table A1's thresholds where a surveyed consistent candidate has
    # on average at least this many consistent sources (redundant views: a video sequence),
    # else the relaxed ones (colmask's; tuned on crane-easy seed 0 and Sceaux)
    dynamic_min_sources: float = 4.7
    relaxed_strong: float = 0.10  # a third of Table A1's; chance agreement scores ~0.05
    relaxed_weak: float = 0.15
    survey_stride: int = 4  # px between the surveyed pixels of a reference image
    survey_images: int = 16  # reference images surveyed at most, evenly spread over the set
    num_sources: int = 10  # best-ranked views each reference is checked against
    input_type: str = "geometric"  # which maps to fuse (COLMAP: photometric / geometric)
    map_cache: int = 16  # source maps kept in memory (bounded)
    # px at a 640 px longest side: a point fused from this close to an occluder of the masks
    # needs near_occluder_consistent sources (0 = off; without masks there is no band;
    # docs/dense.md, "Near an occluder, more support")
    near_occluder: float = 16.0
    near_occluder_consistent: int = 2
    # point and normal: the mean over the reference and its supporting sources (ACMM);
    # False: the reference pixel's own (APD-MVS, the paper's)
    average: bool = False
    # px at a 640 px longest side, scaled with the map's area: a depth-map segment smaller
    # than this (speckles) gives no point and supports none (OpenMVS's nSpeckleSize; 0 =
    # off); off where the masks mark an occluder (docs/dense.md, "Speckles")
    speckle_size: float = 0.0
    speckle_step: float = 0.02  # relative depth: neighbours closer than this are one segment


#: ``paper`` is Table A1 (its dynamic thresholds always, APD-MVS's points); ``default`` and
#: ``fast`` (fewer sources) choose the thresholds from the maps, average each point over
#: its supporting pixels (docs/dense.md, "Averaged points") and leave the speckles out
PRESETS = {
    "paper": FusionOptions(dynamic=True),
    "default": FusionOptions(average=True, speckle_size=64.0),
    "fast": FusionOptions(num_sources=6, average=True, speckle_size=64.0),
}


class _Maps:
    """One view's maps at depth-map resolution, in world terms where fusion needs them."""

    def __init__(self, ws, view: View, masks: DenseMasks | None, kind: str,
                 near_occluder: float = 0.0, speckle: tuple[float, float] = (0.0, 0.02)
                 ) -> None:
        self.view, self._ws = view, ws
        self._rgb: np.ndarray | None = None
        self.depth = read_array(depth_map_path(ws.root, view.name, kind))
        # +inf passes every `depth > 0` below: a non-finite depth is no depth, as 0 is
        self.depth[~np.isfinite(self.depth)] = 0.0
        drop = speckles(self.depth, *speckle)
        self.depth[drop] = 0.0
        self.speckle_px, self.depth_px = int(drop.sum()), int(np.count_nonzero(self.depth))
        h, w = self.depth.shape
        normal = read_array(normal_map_path(ws.root, view.name, kind))
        if normal.shape != (h, w, 3):
            raise ColmaskError(
                f"normal map {normal_map_path(ws.root, view.name, kind)} is {normal.shape}, "
                f"its depth map {h}x{w}"
            )
        self.normal_world = normal @ view.R  # R^T n, row vectors
        sx, sy = w / view.width, h / view.height
        self.K = view.K.copy()
        self.K[0] *= sx
        self.K[1] *= sy
        read = masks.read(view) if masks is not None else None  # one read for both maps
        valid = masks.valid(view, read) if masks is not None else None
        if valid is not None and valid.shape != (h, w):
            # as COLMAP: box-filtered, masked only where no valid pixel is under the depth pixel
            valid = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0
        self.valid = np.ones((h, w), bool) if valid is None else valid
        self.near = np.zeros((h, w), bool)  # close to an occluder: needs more support
        if masks is not None and near_occluder > 0:
            near = masks.near_occluder(view, near_occluder, read).astype(np.uint8)
            self.near = cv2.resize(near, (w, h), interpolation=cv2.INTER_NEAREST) > 0
        weak_path = ws.root / "stereo" / "weak_maps" / f"{view.name}.{kind}.bin"
        self.weak = read_array(weak_path) > 0.5 if weak_path.is_file() else np.zeros((h, w), bool)
        if self.weak.shape != (h, w):
            self.weak = np.zeros((h, w), bool)

    @property
    def rgb(self) -> np.ndarray:
        """The image at depth-map resolution, read once."""
        if self._rgb is None:
            rgb = self._ws.read_rgb(self.view)
            h, w = self.depth.shape
            if rgb.shape[:2] != (h, w):
                rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            self._rgb = rgb
        return self._rgb


@dataclass
class _Checked:
    """What a reference's candidate pixels got from their sources (one entry per candidate)."""

    X: np.ndarray  # [N x 3] world point of each candidate, m
    n: np.ndarray  # [N x 3] its world normal
    count: np.ndarray  # [N] consistent sources (Eq. 20 and Eq. 21)
    dyn: np.ndarray  # [N] sum over them of exp(-(reproj + 200 reldepth + 10 angle))
    support: list  # (source index, good [N], v [N], u [N]) per source
    term_sums: np.ndarray  # [3] reprojection, depth and normal terms summed over the pairs
    pairs: int  # consistent (candidate, source) pairs
    rgb_sum: np.ndarray | None  # [N x 3] colour summed over the reference and its support
    X_sum: np.ndarray | None  # [N x 3] with ``average``: points summed the same way
    n_sum: np.ndarray | None


def _check_sources(ws, view: View, ref: _Maps, ys: np.ndarray, xs: np.ndarray,
                   source_ids: list[int], maps, o: FusionOptions, colour: bool) -> _Checked:
    """Eq. 20-21 for the reference pixels (``xs``, ``ys``) of ``view`` against each source:
    projection in front, inside and on a mask-valid source pixel with a depth, then
    reprojection, relative depth and normal angle within the thresholds."""
    cos_max = np.cos(np.radians(o.max_normal_error_deg))
    z = ref.depth[ys, xs].astype(np.float64)
    pix = np.stack([xs, ys, np.ones_like(xs)], 1).astype(np.float64)
    X_cam = (pix @ np.linalg.inv(ref.K).T) * z[:, None]
    X = (X_cam - view.t) @ view.R  # world: R^T (X_cam - t)
    n_ref = ref.normal_world[ys, xs].astype(np.float64)
    count = np.zeros(len(z), np.int32)
    dyn = np.zeros(len(z))
    term_sums = np.zeros(3)
    pairs = 0
    support = []
    # sums over the reference and its supporting sources
    rgb_sum = ref.rgb[ys, xs].astype(np.float64) if colour else None
    X_sum, n_sum = (X.copy(), n_ref.copy()) if o.average else (None, None)
    for j in source_ids:
        src_view = ws.views[j]
        src = maps(src_view)
        hs, wsrc = src.depth.shape
        p = (X @ src_view.R.T + src_view.t) @ src.K.T
        front = p[:, 2] > 0
        u = np.round(p[:, 0] / np.where(front, p[:, 2], 1)).astype(np.int64)
        v = np.round(p[:, 1] / np.where(front, p[:, 2], 1)).astype(np.int64)
        inside = front & (u >= 0) & (u < wsrc) & (v >= 0) & (v < hs)
        uc, vc = np.clip(u, 0, wsrc - 1), np.clip(v, 0, hs - 1)
        d_s = src.depth[vc, uc].astype(np.float64)
        # Eq. 21: the source supports the candidate only through a mask-valid pixel
        ok = inside & src.valid[vc, uc] & (d_s > 0)
        src_pix = np.stack([uc, vc, np.ones_like(uc)], 1).astype(np.float64)
        X_s = ((src_pix @ np.linalg.inv(src.K).T) * d_s[:, None] - src_view.t) @ src_view.R
        back = (X_s @ view.R.T + view.t) @ ref.K.T
        z_back = back[:, 2]
        safe = np.where(np.abs(z_back) > 1e-12, z_back, 1)
        reproj = np.hypot(back[:, 0] / safe - xs, back[:, 1] / safe - ys)
        rel = np.abs(z_back - z) / z
        cos = np.clip(np.sum(n_ref * src.normal_world[vc, uc], 1), -1, 1)
        good = (
            ok
            & (z_back > 0)
            & (reproj < o.max_reproj_error)
            & (rel < o.max_depth_error)
            & (cos > cos_max)
        )
        count += good
        g = np.nonzero(good)[0]
        terms = np.stack([reproj[g], 200 * rel[g], 10 * np.arccos(cos[g])])
        dyn[g] += np.exp(-terms.sum(0))
        term_sums += terms.sum(1)
        pairs += len(g)
        if colour:
            rgb_sum[g] += src.rgb[vc[g], uc[g]]
        if o.average:
            X_sum[g] += X_s[g]
            n_sum[g] += src.normal_world[vc[g], uc[g]]
        support.append((j, good, vc, uc))
    return _Checked(X=X, n=n_ref, count=count, dyn=dyn, support=support, term_sums=term_sums,
                    pairs=pairs, rgb_sum=rgb_sum, X_sum=X_sum, n_sum=n_sum)


def _consistency(tally: dict, term_sums: np.ndarray) -> dict:
    """fuse_report's ``consistency``: the share of candidates with a consistent source, the
    share of those kept, and the mean of each term of APD's dynamic score over the
    consistent (candidate, source) pairs (docs/dense.md, "The dynamic-consistency test")."""
    pairs = max(tally["pairs"], 1)
    return {
        "candidates": tally["candidates"],
        "consistent_share": round(tally["consistent"] / max(tally["candidates"], 1), 4),
        "kept_share_of_consistent": round(tally["kept"] / max(tally["consistent"], 1), 4),
        "consistent_pairs": tally["pairs"],
        "mean_terms": {name: round(float(v) / pairs, 4) for name, v in
                       zip(("reprojection", "depth", "normal"), term_sums, strict=True)},
    }


class _Inputs:
    """The workspace, masks, views with maps, each one's ranked sources and a bounded cache
    of their maps."""

    def __init__(self, workspace: Path, masks_dir: Path | None, o: FusionOptions,
                 mask_margin: float | None) -> None:
        workspace = Path(workspace)
        self.ws = ws = read_workspace(workspace)
        margin = MASK_MARGIN if mask_margin is None else mask_margin
        if o.near_occluder < 0 or o.near_occluder_consistent < 1:
            raise ColmaskError("--near-occluder needs 0 or more px and "
                               "--near-occluder-consistent 1 or more views")
        if o.speckle_size < 0 or o.speckle_step <= 0:
            raise ColmaskError(f"speckle_size needs 0 or more px and speckle_step more than "
                               f"0, got {o.speckle_size} and {o.speckle_step}")
        self.masks = DenseMasks(ws, masks_dir, margin) if masks_dir is not None else None
        self.speckle, self.speckle_report = _speckle_rule(o, self.masks)
        self._speckle_px: dict[int, tuple[int, int]] = {}  # view: (speckle px, depth px)
        self.have = [v for v in ws.views
                     if depth_map_path(workspace, v.name, o.input_type).is_file()]
        self.missing = [v.name for v in ws.views if v not in self.have]
        if not self.have:
            raise ColmaskError(
                f"no {o.input_type} depth maps in {workspace / 'stereo' / 'depth_maps'}; "
                "run colmask mvs first"
            )
        have_ids = {v.index for v in self.have}
        selection = ViewSelectionOptions(max_candidates=64)
        self.sources = {
            v.index: [i for i, _ in rank_sources(ws, v, selection) if i in have_ids][
                : o.num_sources]
            for v in self.have
        }
        self._o = o
        self._cache: OrderedDict[int, _Maps] = OrderedDict()

    def maps(self, view: View) -> _Maps:
        cache = self._cache
        if view.index in cache:
            cache.move_to_end(view.index)
            return cache[view.index]
        m = _Maps(self.ws, view, self.masks, self._o.input_type, self._o.near_occluder,
                  self.speckle)
        self._speckle_px[view.index] = (m.speckle_px, m.depth_px)
        cache[view.index] = m
        while len(cache) > self._o.map_cache:
            cache.popitem(last=False)
        return m


    def speckles(self) -> dict:
        """fuse_report's ``speckles``: the rule's decision and the share of the maps' depths
        it removed."""
        removed = sum(r for r, _ in self._speckle_px.values())
        kept = sum(k for _, k in self._speckle_px.values())
        return {**self.speckle_report,
                "removed_share": round(removed / max(removed + kept, 1), 4)}


def _speckle_rule(o: FusionOptions, masks: DenseMasks | None) -> tuple[tuple, dict]:
    """(size, step) the maps are read with, and why: ``speckle_size`` unless the masks
    mark an occluder in any image, where the maps come from the stricter cost cut of the
    ``default`` depth preset and the filter cost the crane's F1 (docs/dense.md, "Speckles")."""
    if o.speckle_size <= 0:
        return (0.0, o.speckle_step), {"size": 0.0, "step": o.speckle_step, "why": "off"}
    found = masks.occluder_image() if masks is not None else None
    if found is not None:
        return (0.0, o.speckle_step), {
            "size": 0.0, "step": o.speckle_step,
            "why": f"the masks mark occluders ({found} and maybe others): no speckle filter"}
    why = "no mask marks an occluder" if masks is not None else "no masks"
    return (o.speckle_size, o.speckle_step), {"size": o.speckle_size, "step": o.speckle_step,
                                              "why": why}


def _survey(inputs: _Inputs, o: FusionOptions) -> dict:
    """The geometric checks of Eqs. 20-21 on a grid of pixels (every ``survey_stride`` px) of
    up to ``survey_images`` reference images spread over the set, nothing marked used: how
    many sources agree with a consistent candidate, and what Table A1's test would keep."""
    have = inputs.have
    step = max(1, -(-len(have) // max(o.survey_images, 1)))
    count, passed, candidates = [], [], 0
    for view in have[::step]:
        ref = inputs.maps(view)
        grid = np.zeros(ref.depth.shape, bool)
        grid[::o.survey_stride, ::o.survey_stride] = True
        ys, xs = np.nonzero((ref.depth > 0) & ref.valid & grid)
        c = _check_sources(inputs.ws, view, ref, ys, xs, inputs.sources[view.index],
                           inputs.maps, o, colour=False)
        cons = c.count >= o.min_consistent
        factor = np.where(ref.weak[ys, xs], o.dynamic_weak, o.dynamic_strong)
        candidates += len(xs)
        count.append(c.count[cons])
        passed.append((c.dyn > factor * c.count)[cons])
    count = np.concatenate(count) if count else np.zeros(0)
    passed = np.concatenate(passed) if passed else np.zeros(0, bool)
    return {
        "images": len(have[::step]),
        "stride_px": o.survey_stride,
        "candidates": candidates,
        "consistent_share": round(len(count) / max(candidates, 1), 4),
        "mean_consistent_sources": round(float(count.mean()) if len(count) else 0.0, 3),
        "table_a1_kept_share_of_consistent": round(float(passed.mean()) if len(passed)
                                                   else 0.0, 4),
    }


def choose_dynamic(survey: dict, o: FusionOptions) -> tuple[float, float, str]:
    """The dynamic thresholds (strong, weak) the default applies to these maps, and why.

    Table A1's test keeps a few percent of the consistent candidates on crane renders and
    photographs alike. Where a consistent candidate has many agreeing sources (a video
    sequence: every ground point seen by many frames) another view of the same surface
    passes it, F1 holds and what it removes are chance agreements such as occluder pixels
    the masks missed; where few views agree (a photo set) the points it rejects are the
    cloud, and the relaxed thresholds keep noisy real agreement while still rejecting
    chance agreement (docs/dense.md, "Which thresholds the default applies")."""
    mean = survey["mean_consistent_sources"]
    if mean >= o.dynamic_min_sources:
        return o.dynamic_strong, o.dynamic_weak, (
            f"a consistent candidate has {mean:.2f} consistent sources on average, >= "
            f"{o.dynamic_min_sources:g}: redundant views (a sequence), Table A1's thresholds")
    kept = 100 * survey["table_a1_kept_share_of_consistent"]
    return o.relaxed_strong, o.relaxed_weak, (
        f"a consistent candidate has {mean:.2f} consistent sources on average, < "
        f"{o.dynamic_min_sources:g}: few views agree, where Table A1's thresholds would keep "
        f"{kept:.1f} % of the consistent candidates; relaxed thresholds")


def _choose(inputs: _Inputs, o: FusionOptions) -> dict:
    """fuse_report's ``dynamic``: the setting, whether the test ran, its thresholds, by
    which rule and why; with the default (None) the survey the choice read."""
    setting = {None: "auto", True: "on", False: "off"}[o.dynamic]
    if o.dynamic is not None:
        why = ("--no-dynamic: the geometric checks alone" if not o.dynamic else
               "--dynamic or the paper preset: Table A1's thresholds")
        return {"setting": setting, "applied": o.dynamic, "strong": o.dynamic_strong,
                "weak": o.dynamic_weak, "rule": "explicit", "why": why, "survey": None}
    survey = _survey(inputs, o)
    strong, weak, why = choose_dynamic(survey, o)
    return {"setting": setting, "applied": True, "strong": strong, "weak": weak,
            "rule": "mean_consistent_sources", "why": why, "survey": survey}


def reference_path(cloud: Path) -> Path:
    """``<cloud>.ref.npz``: each fused point's reference image and pixel (module docstring)."""
    return Path(cloud).with_suffix(".ref.npz")


def fuse(
    workspace: Path,
    out_ply: Path,
    masks_dir: Path | None = None,
    options: FusionOptions | None = None,
    overwrite: bool = False,
    mask_margin: float | None = None,
) -> Path:
    """Fuse ``workspace/stereo`` depth and normal maps into ``out_ply``; returns ``out_ply``.

    Writes ``fuse_report.json`` beside the PLY. ``masks_dir``: validity masks in
    the undistorted frame, COLMAP naming (None = no mask constraint), their occluders
    grown by ``mask_margin`` as in ``colmask mvs`` (None = ``MASK_MARGIN``).
    """
    o = options or FusionOptions()
    workspace, out_ply = Path(workspace), Path(out_ply)
    refuse_existing_file(out_ply, overwrite=overwrite)
    timer = StageTimer()
    with timer("read_model"):
        inputs = _Inputs(workspace, masks_dir, o, mask_margin)
        ws, masks, have, missing = inputs.ws, inputs.masks, inputs.have, inputs.missing
        sources, maps = inputs.sources, inputs.maps

    # used[i]: pixels already fused or masked; kept for every view (bool, 1 byte per pixel)
    used: dict[int, np.ndarray] = {}
    xyz_all, normal_all, rgb_all, ref_all = [], [], [], []
    map_size: dict[int, tuple[int, int]] = {}
    position = {v.index: i for i, v in enumerate(have)}  # index into the sidecar's names
    per_image = {}
    # what the candidates pass, and the dynamic test's terms over the consistent pairs
    tally = {"candidates": 0, "consistent": 0, "kept": 0, "pairs": 0}
    term_sums = np.zeros(3)  # reprojection px, 200 relative depth, 10 angle rad
    with timer("survey"):
        chosen = _choose(inputs, o)
    with timer("fusion"):
        for view in progress(have, desc="fuse", total=len(have)):
            ref = maps(view)
            if view.index not in used:
                used[view.index] = ~ref.valid
            h, w = ref.depth.shape
            ys, xs = np.nonzero((ref.depth > 0) & ~used[view.index])
            c = _check_sources(ws, view, ref, ys, xs, sources[view.index], maps, o,
                               colour=True)
            count, dyn, support, X, n_ref, rgb_sum = c.count, c.dyn, c.support, c.X, c.n, c.rgb_sum
            X_sum, n_sum = c.X_sum, c.n_sum
            term_sums += c.term_sums
            tally["pairs"] += c.pairs
            keep = (count >= o.min_consistent) & (
                ~ref.near[ys, xs] | (count >= o.near_occluder_consistent)
            )
            if chosen["applied"]:
                factor = np.where(ref.weak[ys, xs], chosen["weak"], chosen["strong"])
                keep &= dyn > factor * count
            for j, good, vc, uc in support:
                sel = good & keep
                if j not in used:
                    used[j] = ~maps(ws.views[j]).valid
                used[j][vc[sel], uc[sel]] = True
            used[view.index][ys[keep], xs[keep]] = True
            tally["candidates"] += len(xs)
            tally["consistent"] += int((count >= o.min_consistent).sum())
            tally["kept"] += int(keep.sum())
            views = (count + 1)[:, None]  # the reference and its supporting sources
            if o.average:
                X = X_sum / views
                n_ref = n_sum / np.linalg.norm(n_sum, axis=1, keepdims=True).clip(1e-12)
            xyz_all.append(X[keep].astype(np.float32))
            normal_all.append(n_ref[keep].astype(np.float32))
            rgb_all.append(np.round(rgb_sum[keep] / views[keep]).astype(np.uint8))
            ref_all.append(np.stack([np.full(int(keep.sum()), position[view.index]), xs[keep],
                                     ys[keep]], 1).astype(np.int32))
            map_size[view.index] = (w, h)
            per_image[view.name] = {"candidates": int(len(xs)), "fused": int(keep.sum())}
    with timer("write"):
        xyz = np.concatenate(xyz_all) if xyz_all else np.zeros((0, 3), np.float32)
        normals = np.concatenate(normal_all) if normal_all else np.zeros((0, 3), np.float32)
        rgb = np.concatenate(rgb_all) if rgb_all else np.zeros((0, 3), np.uint8)
        refs = np.concatenate(ref_all) if ref_all else np.zeros((0, 3), np.int32)
        with atomic_path(reference_path(out_ply), ".npz") as tmp:
            np.savez(tmp, names=np.array([v.name for v in have]), image=refs[:, 0],
                     xy=refs[:, 1:], image_size=np.array([(v.width, v.height) for v in have]),
                     map_size=np.array([map_size[v.index] for v in have]))
        write_ply(out_ply, xyz, normals, rgb)
    report = {
        "images": len(have),
        "seconds": timer.as_dict(),
        "points": int(len(xyz)),
        "peak_rss_mib": peak_rss_mib(),
        **(masks.report() if masks is not None else {"masks": None}),
        "missing_depth_maps": missing,
        "consistency": _consistency(tally, term_sums),
        "dynamic": chosen,
        "speckles": inputs.speckles(),
        "options": dataclasses.asdict(o),
        "per_image": per_image,
        "cloud": str(out_ply),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json(out_ply.parent / "fuse_report.json", report)
    return out_ply
