"""Mask-consistent depth-map fusion (paper section 3.4.3, Eqs. 20-21; APD-MVS's fusion).

Each reference pixel with a depth is back-projected; a source view supports
it only if the projection lands on a mask-valid source pixel (Eq. 21) and
the source depth, projected back, agrees: reprojection < 2 px, relative depth
< 0.01, normal angle < 10 deg (Eq. 20, Table A1). A point is kept with at
least one supporting source and APD's dynamic consistency
``sum exp(-(reproj + 200 reldepth + 10 angle)) > f * n_consistent`` (f = 0.45
for weak reference pixels, 0.30 otherwise). Kept points mark their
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

from colmask.dense.masks import MASK_MARGIN, DenseMasks
from colmask.dense.ply import write_ply
from colmask.dense.views import ViewSelectionOptions, rank_sources
from colmask.dense.workspace import View, read_workspace
from colmask.depth_maps import depth_map_path, normal_map_path, read_array
from colmask.errors import ColmaskError
from colmask.files import atomic_path, refuse_existing_file, write_json
from colmask.progress import progress
from colmask.report import StageTimer, peak_rss_mib


@dataclass(frozen=True, kw_only=True)
class FusionOptions:
    max_reproj_error: float = 2.0  # px, tau_r (Table A1)
    max_depth_error: float = 0.01  # relative, tau_d (Table A1)
    max_normal_error_deg: float = 10.0  # deg, tau_n (Table A1)
    min_consistent: int = 1  # supporting source views (Table A1: at least one)
    dynamic_strong: float = 0.30  # dynamic-consistency factor, strong pixels (Table A1)
    dynamic_weak: float = 0.45  # dynamic-consistency factor, weak pixels (Table A1)
    dynamic: bool = True  # APD's dynamic-consistency test on top of the geometric checks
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


PRESETS = {"paper": FusionOptions(), "fast": FusionOptions(num_sources=6)}


class _Maps:
    """One view's maps at depth-map resolution, in world terms where fusion needs them."""

    def __init__(self, ws, view: View, masks: DenseMasks | None, kind: str,
                 near_occluder: float = 0.0) -> None:
        self.view, self._ws = view, ws
        self._rgb: np.ndarray | None = None
        self.depth = read_array(depth_map_path(ws.root, view.name, kind))
        # +inf passes every `depth > 0` below: a non-finite depth is no depth, as 0 is
        self.depth[~np.isfinite(self.depth)] = 0.0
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
        ws = read_workspace(workspace)
        margin = MASK_MARGIN if mask_margin is None else mask_margin
        if o.near_occluder < 0 or o.near_occluder_consistent < 1:
            raise ColmaskError("--near-occluder needs 0 or more px and "
                               "--near-occluder-consistent 1 or more views")
        masks = DenseMasks(ws, masks_dir, margin) if masks_dir is not None else None
        have = [v for v in ws.views if depth_map_path(workspace, v.name, o.input_type).is_file()]
        missing = [v.name for v in ws.views if v not in have]
        if not have:
            raise ColmaskError(
                f"no {o.input_type} depth maps in {workspace / 'stereo' / 'depth_maps'}; "
                "run colmask mvs first"
            )
        have_ids = {v.index for v in have}
        selection = ViewSelectionOptions(max_candidates=max(o.num_sources, 1))
        sources = {
            v.index: [
                i
                for i, _ in rank_sources(ws, v, dataclasses.replace(selection, max_candidates=64))
                if i in have_ids
            ][: o.num_sources]
            for v in have
        }

    cache: OrderedDict[int, _Maps] = OrderedDict()

    def maps(view: View) -> _Maps:
        if view.index in cache:
            cache.move_to_end(view.index)
            return cache[view.index]
        m = _Maps(ws, view, masks, o.input_type, o.near_occluder)
        cache[view.index] = m
        while len(cache) > o.map_cache:
            cache.popitem(last=False)
        return m

    # used[i]: pixels already fused or masked; kept for every view (bool, 1 byte per pixel)
    used: dict[int, np.ndarray] = {}
    xyz_all, normal_all, rgb_all, ref_all = [], [], [], []
    map_size: dict[int, tuple[int, int]] = {}
    position = {v.index: i for i, v in enumerate(have)}  # index into the sidecar's names
    per_image = {}
    # what the candidates pass, and the dynamic test's terms over the consistent pairs
    tally = {"candidates": 0, "consistent": 0, "kept": 0, "pairs": 0}
    term_sums = np.zeros(3)  # reprojection px, 200 relative depth, 10 angle rad
    cos_max = np.cos(np.radians(o.max_normal_error_deg))
    with timer("fusion"):
        for view in progress(have, desc="fuse", total=len(have)):
            ref = maps(view)
            if view.index not in used:
                used[view.index] = ~ref.valid
            h, w = ref.depth.shape
            ys, xs = np.nonzero((ref.depth > 0) & ~used[view.index])
            z = ref.depth[ys, xs].astype(np.float64)
            pix = np.stack([xs, ys, np.ones_like(xs)], 1).astype(np.float64)
            X_cam = (pix @ np.linalg.inv(ref.K).T) * z[:, None]
            X = (X_cam - view.t) @ view.R  # world: R^T (X_cam - t)
            n_ref = ref.normal_world[ys, xs].astype(np.float64)
            count = np.zeros(len(z), np.int32)
            dyn = np.zeros(len(z))
            support = []
            # sums over the reference and its supporting sources
            rgb_sum = ref.rgb[ys, xs].astype(np.float64)
            X_sum, n_sum = (X.copy(), n_ref.copy()) if o.average else (None, None)
            for j in sources[view.index]:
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
                tally["pairs"] += len(g)
                rgb_sum[g] += src.rgb[vc[g], uc[g]]
                if o.average:
                    X_sum[g] += X_s[g]
                    n_sum[g] += src.normal_world[vc[g], uc[g]]
                support.append((j, good, vc, uc))
            keep = (count >= o.min_consistent) & (
                ~ref.near[ys, xs] | (count >= o.near_occluder_consistent)
            )
            if o.dynamic:
                factor = np.where(ref.weak[ys, xs], o.dynamic_weak, o.dynamic_strong)
                keep &= dyn > factor * count
            for j, good, vc, uc in support:
                sel = good & keep
                if j not in used:
                    used[j] = ~maps(ws.views[j]).valid
                used[j][vc[sel], uc[sel]] = True
            used[view.index][ys[keep], xs[keep]] = True
            tally["candidates"] += len(z)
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
            per_image[view.name] = {"candidates": int(len(z)), "fused": int(keep.sum())}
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
        "options": dataclasses.asdict(o),
        "per_image": per_image,
        "cloud": str(out_ply),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json(out_ply.parent / "fuse_report.json", report)
    return out_ply
