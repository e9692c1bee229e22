"""Pose-aware mask refinement: after a first SfM, the scene tells which masked pixels it explains.

The segmenter judges each pixel from two-view image motion alone, and on footage it was
not built on it masks textured ground, asphalt grain or a wall's parallax as occluder
(docs/benchmarks.md, the evaluation set: precision 0.65-0.79 on the held-out crane
variants). Once SfM has run, every 3D point of the sparse model is a piece of the scene
with a known position. Projected into an image where its pixel is masked, it either
looks there as it looks where it was observed (the mask hides scene: a false occluder)
or it does not (something stands in front of it: the occluder). Per masked pixel:

1. Every model point whose projection lands inside this image's occluder mask, in front
   of the camera, is compared with its observation in the registered image nearest in
   the sequence (never this one): the best NCC of two ``patch`` x ``patch`` grey patches
   over source shifts of up to ``search`` px, over the pixels masked here and valid
   there only, so that a
   point beside a mask's edge does not match through its unmasked half. Both sides must
   be textured (grey standard deviation >= ``min_texture``); NCC
   >= ``ncc_scene`` is scene, NCC < ``ncc_occluder`` is occluder, anything between is
   no evidence.
2. Each masked pixel takes the verdict of its nearest projected point within
   ``radius`` px. A pixel whose nearest point is scene is freed, unless an occluder
   point lies within ``radius`` of it too (a cable crossing textured ground keeps its
   pixels: the ground points behind it do not match).
3. A connected occluder region is freed whole when at least ``min_points`` of its points
   carry evidence and at least ``region_share`` of them are scene.

Images the model did not register keep their masks. Nothing is ever added to a mask: the
refinement can only free pixels, so an abstained (border-only) image stays as it is.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_json
from colmask.images import list_images
from colmask.io.binary import read_json
from colmask.io.mask_files import CAMERA_MASK, find_masks, read_mask, write_mask
from colmask.progress import progress

REPORT = "refine_report.json"


@dataclass(frozen=True, kw_only=True)
class RefineOptions:
    patch: int = 11  # px, side of the compared grey patches (odd); colmask's choice
    search: int = 1  # px, the source patch is also compared shifted by up to this, each axis
    min_texture: float = 4.0  # grey levels, patch standard deviation below which a patch is flat
    min_pixels: int = 20  # px, masked pixels of a patch needed to compare it
    ncc_scene: float = 0.7  # NCC at or above which the masked pixel shows the point (scene)
    ncc_occluder: float = 0.4  # NCC below which something hides the point (occluder)
    radius: float = 6.0  # px, reach of one point's verdict
    min_points: int = 3  # points with evidence a region needs before it is freed whole
    region_share: float = 0.7  # share of a region's points that must be scene to free it
    changed_share: float = 0.002  # mean share of pixels freed above which SfM is worth redoing


def _grey(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ColmaskError(f"cannot read image {path}")
    return image.astype(np.float32)


def _patches(grey: np.ndarray, xy: np.ndarray, size: int) -> np.ndarray:
    """[N x size*size] float32 grey patches centred on ``xy`` [N x 2] px (sub-pixel)."""
    out = np.empty((len(xy), size * size), np.float32)
    for i, (x, y) in enumerate(xy):
        out[i] = cv2.getRectSubPix(grey, (size, size), (float(x), float(y))).ravel()
    return out


def _ncc(a: np.ndarray, b: np.ndarray, weight: np.ndarray, min_texture: float,
         min_pixels: int) -> np.ndarray:
    """Row-wise NCC of [N x P] patches over the pixels ``weight`` [N x P] bool selects.

    NaN where fewer than ``min_pixels`` are selected or either side is flat there. Only
    the masked pixels of a patch are compared: one beside the mask's edge would otherwise
    match through its unmasked half and free the occluder's edge (a cable is all edge).
    """
    w = weight.astype(np.float32)
    n = w.sum(1)
    safe = np.maximum(n, 1)[:, None]
    a = a - (a * w).sum(1, keepdims=True) / safe
    b = b - (b * w).sum(1, keepdims=True) / safe
    sa = np.sqrt((a * a * w).sum(1) / safe[:, 0])
    sb = np.sqrt((b * b * w).sum(1) / safe[:, 0])
    ncc = (a * b * w).sum(1) / safe[:, 0] / np.maximum(sa * sb, 1e-6)
    ncc[(n < min_pixels) | (sa < min_texture) | (sb < min_texture)] = np.nan
    return ncc


def _best_ncc(patches: np.ndarray, inside: np.ndarray, source_xy: np.ndarray,
              source: np.ndarray, source_valid: np.ndarray, options: RefineOptions) -> np.ndarray:
    """The highest masked NCC of ``patches`` against the source image around ``source_xy``,
    over shifts of up to ``options.search`` px (a projection is off by a pixel or so).

    No blur: blurring would spread the scene's texture across the mask's edge into the
    occluder's pixels, which then match.
    """
    best = np.full(len(patches), np.nan)
    r = options.search
    valid = source_valid.astype(np.float32)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            at = source_xy + (dx, dy)
            weight = inside & (_patches(valid, at, options.patch) > 0.5)
            ncc = _ncc(patches, _patches(source, at, options.patch), weight,
                       options.min_texture, options.min_pixels)
            best = np.fmax(best, ncc)
    return best


@dataclass
class _Model:
    """The sparse model as arrays: points, and every observation of them."""

    xyz: np.ndarray  # [P x 3]
    obs_point: np.ndarray  # [O] point row of each observation
    obs_image: np.ndarray  # [O] image id
    obs_xy: np.ndarray  # [O x 2] px
    names: dict[int, str]  # image id -> name
    poses: dict[int, np.ndarray]  # image id -> cam_from_world [3 x 4]
    cameras: dict[int, Any]  # image id -> pycolmap camera


def _load_model(model_dir: Path) -> _Model:
    from colmask.io.colmap_model import read_model

    model = read_model(model_dir)
    ids = list(model.points3D)
    row = {pid: i for i, pid in enumerate(ids)}
    xyz = np.array([model.points3D[pid].xyz for pid in ids], np.float64).reshape(-1, 3)
    points, images, xy = [], [], []
    posed = [k for k, image in model.images.items() if image.has_pose]
    for image_id in posed:
        for p in model.images[image_id].points2D:
            if p.has_point3D():
                points.append(row[p.point3D_id])
                images.append(image_id)
                xy.append(p.xy)
    return _Model(
        xyz=xyz,
        obs_point=np.asarray(points, np.int64),
        obs_image=np.asarray(images, np.int64),
        obs_xy=np.asarray(xy, np.float64).reshape(-1, 2),
        names={k: model.images[k].name for k in posed},
        poses={k: model.images[k].cam_from_world().matrix() for k in posed},
        cameras={k: model.cameras[model.images[k].camera_id] for k in posed},
    )


def _project(model: _Model, image_id: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the points in front of ``image_id``'s camera that land inside it, and their xy."""
    pose = model.poses[image_id]
    cam = model.xyz @ pose[:, :3].T + pose[:, 3]
    front = np.flatnonzero(cam[:, 2] > 1e-6)
    if len(front) == 0:
        return front, np.zeros((0, 2))
    xy = np.asarray(model.cameras[image_id].img_from_cam(cam[front]), np.float64).reshape(-1, 2)
    w, h = size
    inside = np.isfinite(xy).all(1) & (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & \
        (xy[:, 0] <= w - 1) & (xy[:, 1] <= h - 1)
    return front[inside], xy[inside]


def _nearest_observation(model: _Model, image_id: int, obs_order: np.ndarray, here: int,
                         rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point row: the registered image nearest to ``image_id`` (sequence position
    ``here``) that observes it (-1 if none), and the observation's xy. ``obs_order``: the
    sequence position of every observation's image."""
    source = np.full(len(rows), -1, np.int64)
    xy = np.zeros((len(rows), 2))
    slot = np.full(len(model.xyz), -1, np.int64)
    slot[rows] = np.arange(len(rows))
    sel = np.flatnonzero((slot[model.obs_point] >= 0) & (model.obs_image != image_id))
    if len(sel) == 0:
        return source, xy
    gap = np.abs(obs_order[sel] - here)
    target = slot[model.obs_point[sel]]
    first = np.lexsort((gap, target))  # by point, nearest first
    target, sel = target[first], sel[first]
    keep = np.r_[True, target[1:] != target[:-1]]
    source[target[keep]] = model.obs_image[sel[keep]]
    xy[target[keep]] = model.obs_xy[sel[keep]]
    return source, xy


def refine_image(occluder: np.ndarray, points_xy: np.ndarray, ncc: np.ndarray,
                 options: RefineOptions) -> tuple[np.ndarray, dict]:
    """The occluder mask with the pixels the scene explains freed.

    occluder: [H x W] bool; points_xy: [N x 2] projections of model points into this
    image; ncc: [N] their patch NCC with an observation elsewhere (NaN: no evidence).
    """
    h, w = occluder.shape
    points_xy = np.asarray(points_xy, np.float64).reshape(-1, 2)
    xi = np.clip(np.rint(points_xy[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(points_xy[:, 1]).astype(int), 0, h - 1)
    scene = np.isfinite(ncc) & (ncc >= options.ncc_scene)
    blocked = np.isfinite(ncc) & (ncc < options.ncc_occluder)
    info = {"points": int(len(ncc)), "scene_points": int(scene.sum()),
            "occluder_points": int(blocked.sum())}
    if not occluder.any() or not scene.any():
        return occluder, {**info, "freed_ratio": 0.0}

    def near(sel: np.ndarray) -> np.ndarray:
        """Distance of every pixel to the nearest selected point, px."""
        seeds = np.ones((h, w), np.uint8)
        seeds[yi[sel], xi[sel]] = 0
        return cv2.distanceTransform(seeds, cv2.DIST_L2, 5)

    d_scene = near(scene)
    d_block = near(blocked) if blocked.any() else np.full((h, w), np.inf, np.float32)
    # nearest-point verdict: scene nearer than any occluder point, and no occluder point in reach
    freed = occluder & (d_scene <= options.radius) & (d_block > options.radius)

    n, labels = cv2.connectedComponents(occluder.astype(np.uint8), connectivity=8)
    region = labels[yi, xi]
    on = occluder[yi, xi]
    scene_votes = np.bincount(region[on & scene], minlength=n)
    block_votes = np.bincount(region[on & blocked], minlength=n)
    evidence = scene_votes + block_votes
    whole = (evidence >= options.min_points) & (scene_votes >= options.region_share * evidence)
    whole[0] = False
    freed |= whole[labels]
    out = occluder & ~freed
    return out, {**info, "regions_freed": int(whole.sum()),
                 "freed_ratio": round(float(freed.sum()) / (h * w), 6)}


def refine(
    masks: str | Path,
    images: str | Path,
    model: str | Path,
    out: str | Path,
    *,
    options: RefineOptions | None = None,
    overwrite: bool = False,
) -> dict:
    """Write ``masks`` refined by the sparse ``model`` of ``images`` into ``out``.

    Returns the report (also ``out/refine_report.json``): per image the points used and
    the share of pixels freed, and ``changed``: whether the refinement freed enough
    (``changed_share``) for a second SfM to be worth running.
    """
    options = options or RefineOptions()
    masks, images, model_dir = Path(masks), Path(images), Path(model)
    sequence = list_images(images)
    paths = find_masks(masks, sequence.names)
    camera_path = masks / CAMERA_MASK
    camera = read_mask(camera_path, sequence.size) if camera_path.is_file() else None
    sparse = _load_model(model_dir)
    by_name = {name: k for k, name in sparse.names.items()}
    unknown = set(by_name) - set(sequence.names)
    if unknown:
        raise ColmaskError(f"model {model_dir} registers images not in {images}: "
                           f"{', '.join(sorted(unknown)[:3])}")
    position = {name: i for i, name in enumerate(sequence.names)}
    order = {k: position[name] for k, name in sparse.names.items()}
    obs_order = np.array([order[int(k)] for k in sparse.obs_image], np.int64)

    @lru_cache(maxsize=12)  # a frame is the source of its neighbours: read it once
    def frame(j: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``j``'s grey image and its mask's validity."""
        return _grey(sequence.path(j)), read_mask(paths[j], sequence.size)

    out = prepare_output(out, overwrite=overwrite, inputs=[masks, images, model_dir])
    if camera is not None:
        shutil.copyfile(camera_path, out / CAMERA_MASK)
    per_image: list[dict[str, Any]] = []
    half = options.patch // 2
    for index, name in enumerate(progress(sequence.names, desc="refine masks",
                                          total=len(sequence))):
        valid = frame(index)[1]
        border = ~camera if camera is not None else np.zeros_like(valid)
        occluder = ~valid & ~border
        image_id = by_name.get(name)
        if image_id is None or not occluder.any():
            write_mask(out / paths[index].name, valid)
            per_image.append({"image": name, "registered": image_id is not None,
                              "freed_ratio": 0.0})
            continue
        rows, xy = _project(sparse, image_id, sequence.size)
        xi, yi = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
        masked = occluder[yi, xi]
        rows, xy = rows[masked], xy[masked]
        source, source_xy = _nearest_observation(sparse, image_id, obs_order, order[image_id],
                                                 rows)
        seen = source >= 0
        ncc = np.full(len(rows), np.nan)
        patches = _patches(frame(index)[0], xy, options.patch)
        inside = _patches(occluder.astype(np.float32), xy, options.patch) > 0.5
        for other in np.unique(source[seen]):
            sel = source == other
            j = order[int(other)]
            ncc[sel] = _best_ncc(patches[sel], inside[sel], source_xy[sel], *frame(j), options)
        edge = (xy[:, 0] < half) | (xy[:, 1] < half) | (xy[:, 0] > sequence.size[0] - 1 - half) | \
            (xy[:, 1] > sequence.size[1] - 1 - half)
        ncc[edge] = np.nan
        refined, info = refine_image(occluder, xy, ncc, options)
        write_mask(out / paths[index].name, ~(refined | border))
        per_image.append({"image": name, "registered": True, **info})
    freed = float(np.mean([p["freed_ratio"] for p in per_image]))
    report = {
        "images": len(sequence),
        "registered": sum(1 for p in per_image if p["registered"]),
        "mean_freed_ratio": round(freed, 6),
        "changed": freed > options.changed_share,
        "model": model_dir,
        "masks": masks,
        "options": asdict(options),
        "per_image": per_image,
    }
    for extra in ("prompts.json", "masks_report.json"):
        if (masks / extra).is_file():
            data = read_json(masks / extra, extra)
            data["refined"] = {"model": model_dir, "mean_freed_ratio": report["mean_freed_ratio"]}
            write_json(out / extra, data)
    write_json(out / REPORT, report)
    finish_output(out)
    return report
