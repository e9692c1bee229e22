"""Does plain COLMAP break on ``crane-hard`` and do the ground-truth masks repair it?

    python benchmarks/crane_hard_sfm.py [--preset crane-hard] [--seq DIR] [--work DIR]
                                        [--json FILE]

Runs pycolmap SfM twice on the same synthetic sequence, with a fresh database each
time (COLMAP never re-extracts an image already in a database): once without masks
and once with ``gt/masks`` as ``ImageReader.mask_path``. SIFT, sequential matching
(overlap 10, quadratic), incremental mapping with the known PINHOLE intrinsics
fixed. Reports, per condition: registered images in the largest model, camera
position error after a similarity alignment to the true poses (as a fraction of
the scene extent), rotation error, 3D points that live on the occluders, and the
verified two-view edges across each weak temporal boundary (the paper's Table 4).

Deliberately independent of ``colmask.sparse.reconstruct`` so it can check that module.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import pycolmap

from colmask import synth


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |s R src + t - dst|^2 over [N x 3] point pairs."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ d @ vt
    scale = np.trace(np.diag(sig) @ d) / a.var(0).sum()
    return scale, rotation, mu_d - scale * rotation @ mu_s


def run_sfm(seq: Path, work: Path, masks: Path | None, threads: int) -> dict:
    meta = json.loads((seq / "gt" / "meta.json").read_text())
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    database.unlink(missing_ok=True)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model, reader.camera_params = synth.calibration(seq / "gt")
    if masks is not None:
        reader.mask_path = str(masks)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    times = {}
    start = time.perf_counter()
    pycolmap.extract_features(database, seq / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    times["extract"] = time.perf_counter() - start
    start = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    pairing = pycolmap.SequentialPairingOptions(overlap=10, quadratic_overlap=True)
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                              device=pycolmap.Device.cpu)
    times["match"] = time.perf_counter() - start
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.random_seed = 0
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    start = time.perf_counter()
    models = pycolmap.incremental_mapping(database, seq / "images", work / "sparse", options)
    times["map"] = time.perf_counter() - start
    result = evaluate(seq, meta, models)
    result["edges"] = boundary_edges(database, meta)
    result["seconds"] = times
    return result


def boundary_edges(database: Path, meta: dict) -> list[dict]:
    """Verified pairs straddling each weak boundary, with their inlier counts."""
    with pycolmap.Database.open(database) as db:
        name_of = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        edges = []
        for pair_id, geometry in zip(pair_ids, geometries, strict=True):
            i, j = pycolmap.pair_id_to_image_pair(pair_id)
            a, b = sorted((int(name_of[i][6:10]), int(name_of[j][6:10])))
            edges.append((a, b, len(geometry.inlier_matches)))
    out = []
    for lo, hi in meta["weak_boundaries"]:
        cross = [(a, b, n) for a, b, n in edges if a <= lo and b >= hi and n > 0]
        out.append({"boundary": [lo, hi], "verified_edges": len(cross),
                    "inliers": int(sum(n for *_, n in cross))})
    return out


def evaluate(seq: Path, meta: dict, models: dict) -> dict:
    true = pycolmap.Reconstruction(seq / "gt" / "sparse")
    true_by_name = {img.name: img for img in true.images.values()}
    points = np.array([p.xyz for p in true.points3D.values()])
    extent = float(np.linalg.norm(points.max(0) - points.min(0)))
    n_frames = meta["frames"]
    if not models:
        return {"frames": n_frames, "models": 0, "registered": 0, "registered_fraction": 0.0}
    model = max(models.values(), key=lambda m: m.num_reg_images())
    names = sorted(img.name for img in model.images.values() if img.has_pose)
    est = {img.name: img for img in model.images.values() if img.has_pose}
    src = np.array([est[n].projection_center() for n in names])
    dst = np.array([true_by_name[n].projection_center() for n in names])
    scale, rotation, translation = umeyama(src, dst)
    aligned = (scale * (rotation @ src.T)).T + translation
    position_error = np.linalg.norm(aligned - dst, axis=1)
    rotation_error = []
    for n in names:
        r_est = est[n].cam_from_world().rotation.matrix() @ rotation.T
        r_true = true_by_name[n].cam_from_world().rotation.matrix()
        cos = (np.trace(r_est @ r_true.T) - 1) / 2
        rotation_error.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    # consecutive-frame relative rotations need no alignment: they separate a model that
    # is bent (each camera tilted) from one that is merely placed wrongly
    relative = []
    for a, b in zip(names[:-1], names[1:], strict=True):
        r_est = (est[b].cam_from_world().rotation.matrix()
                 @ est[a].cam_from_world().rotation.matrix().T)
        r_true = (true_by_name[b].cam_from_world().rotation.matrix()
                  @ true_by_name[a].cam_from_world().rotation.matrix().T)
        cos = (np.trace(r_est @ r_true.T) - 1) / 2
        relative.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return {
        "frames": n_frames,
        "relative_rotation_error_median_deg": float(np.median(relative)) if relative else 0.0,
        "models": len(models),
        "model_sizes": sorted((m.num_reg_images() for m in models.values()), reverse=True),
        "registered": len(names),
        "registered_fraction": len(names) / n_frames,
        "registered_span": [names[0], names[-1]],
        "scene_extent_m": extent,
        "position_error_median_pct": 100 * float(np.median(position_error)) / extent,
        "position_error_max_pct": 100 * float(position_error.max()) / extent,
        "rotation_error_median_deg": float(np.median(rotation_error)),
        "rotation_error_max_deg": float(np.max(rotation_error)),
        "points3D": model.num_points3D(),
        "points_on_occluder": occluder_points(seq, model),
        "mean_reprojection_error_px": model.compute_mean_reprojection_error(),
    }


def occluder_points(seq: Path, model: pycolmap.Reconstruction) -> int:
    """3D points seen mostly (> 50% of observations) on ground-truth occluder pixels."""
    import cv2

    border = cv2.imread(str(seq / "gt" / "camera_mask.png"), cv2.IMREAD_GRAYSCALE) == 0
    masks = {}
    for img in model.images.values():
        mask = cv2.imread(str(seq / "gt" / "masks" / f"{img.name}.png"), cv2.IMREAD_GRAYSCALE)
        masks[img.image_id] = (mask == 0) & ~border
    count = 0
    for point in model.points3D.values():
        hits = []
        for el in point.track.elements:
            x, y = np.floor(model.images[el.image_id].points2D[el.point2D_idx].xy).astype(int)
            hits.append(masks[el.image_id][y, x])
        count += np.mean(hits) > 0.5
    return int(count)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="crane-hard")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seq", type=Path, help="an existing sequence (default: render one)")
    parser.add_argument("--work", type=Path, default=Path("out/crane_hard_sfm"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    os.environ.setdefault("COLMASK_PROGRESS", "0")
    seq = args.seq
    if seq is None:
        from colmask.synth import generate

        seq = generate(args.work / "seq", preset=args.preset, seed=args.seed, overwrite=True)
    results = {}
    for condition, masks in (("no_masks", None), ("gt_masks", seq / "gt" / "masks")):
        results[condition] = run_sfm(seq, args.work / condition, masks, args.threads)
        print(condition, json.dumps(results[condition]), flush=True)
    print(f"\n{'condition':10} {'registered':>12} {'models':>7} {'pos med/max %':>15} "
          f"{'rot med/max deg':>16} {'rel rot':>8} {'pts':>6} {'on occl.':>8}  "
          "boundary edges (inliers)")
    for condition, r in results.items():
        edges = ", ".join(f"{e['verified_edges']} ({e['inliers']})" for e in r["edges"])
        if not r.get("registered"):
            print(f"{condition:10} {'0/' + str(r['frames']):>12}  no model")
            continue
        print(f"{condition:10} {r['registered']:>5}/{r['frames']:<6} {r['models']:>7} "
              f"{r['position_error_median_pct']:>6.2f}/{r['position_error_max_pct']:<7.2f} "
              f"{r['rotation_error_median_deg']:>7.2f}/{r['rotation_error_max_deg']:<7.2f} "
              f"{r['relative_rotation_error_median_deg']:>8.3f} {r['points3D']:>6} "
              f"{r['points_on_occluder']:>8}  {edges}")
    print(f"load average {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
