"""Dense stage on real photographs, without ground truth: ``$COLMASK_DATA/sceaux``.

    python benchmarks/bench_real_dense.py -o /tmp/sceaux --size 1000 --mvs-preset fast

The 11 photos of the Chateau de Sceaux ((c) 2012 Pierre Moulon, openMVG
ImageDataset_SceauxCastle; 2832 x 2128, intrinsics in ``K.txt``) are resized to
the longest side ``--size``, K with them, and go through ``colmask run`` with the
known intrinsics (PINHOLE) and ``--segmenter`` (``none``: the no-mask run). The
same depth maps are then fused again without APD-MVS's dynamic-consistency
test, and by COLMAP's own fusion
(``pycolmap.stereo_fusion`` with the masks), and the script prints one Markdown
row: registered images, occluder share of the masks, valid depth pixels, fused
points of each fusion, seconds per stage. A rerun resumes ``colmask run`` and
fuses again.

    python benchmarks/bench_real_dense.py -o /tmp/middlebury --middlebury --mvs-preset paper

``--middlebury`` instead measures depth against ground truth on Middlebury 2014
Motorcycle (Scharstein et al., GCPR 2014), the quarter-resolution rectified pair
(741 x 500) with its left disparity map that scikit-image ships
(``skimage.data.stereo_motorcycle``): a two-view workspace (true calibration, sparse
points from SIFT matches on the rectified rows), ``colmask mvs`` with the depth range
of the calibration's ``ndisp`` (as SGBM gets ``numDisparities``), and OpenCV's
StereoSGBM in the same run. Prints bad-1 / bad-2 (share of the pixels with a ground
truth whose disparity is off by more than 1 / 2 px; a pixel without an estimate counts
as bad), the same over the estimated pixels only, the share estimated, and seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

#: the sceaux photos in the real data folder ($COLMASK_DATA); --data names another folder
DATA = Path(os.environ.get("COLMASK_DATA", ".")) / "sceaux" / "images"

#: Motorcycle's calib.txt (Middlebury 2014, full resolution, px and mm), and the scale of the
#: quarter-resolution pair in scikit-image
MOTORCYCLE = {"f": 3979.911, "cx0": 1244.772, "cx1": 1369.115, "cy": 1019.507,
              "baseline_mm": 193.001, "ndisp": 280, "scale": 0.25}


def middlebury_workspace(out: Path) -> tuple[dict, np.ndarray]:
    """Motorcycle as a COLMAP undistorted workspace (text model, m); returns the scaled
    calibration and the left view's true disparity [H x W] (px, non-finite = none)."""
    from skimage.data import stereo_motorcycle

    left, right, disp = stereo_motorcycle()
    c = {k: v * MOTORCYCLE["scale"] for k, v in MOTORCYCLE.items() if k not in ("baseline_mm",
                                                                               "scale")}
    c["baseline"] = MOTORCYCLE["baseline_mm"] / 1000
    c["doffs"] = c["cx1"] - c["cx0"]
    h, w = disp.shape
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "sparse").mkdir(parents=True, exist_ok=True)
    grey = []
    for name, image in (("left.png", left), ("right.png", right)):
        cv2.imwrite(str(out / "images" / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        grey.append(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    # sparse points: SIFT matches on the same row (the pair is rectified), ratio test
    sift = cv2.SIFT_create(4000)
    (kl, dl), (kr, dr) = (sift.detectAndCompute(g, None) for g in grey)
    pairs = []
    for m, n in cv2.BFMatcher().knnMatch(dl, dr, k=2):
        (xl, yl), (xr, yr) = kl[m.queryIdx].pt, kr[m.trainIdx].pt
        d = xl - xr
        if m.distance < 0.7 * n.distance and abs(yl - yr) < 1 and 0 < d < c["ndisp"]:
            pairs.append((xl, yl, xr, yr, d))
    f, B = c["f"], c["baseline"]
    (out / "sparse" / "cameras.txt").write_text(
        f"1 PINHOLE {w} {h} {f} {f} {c['cx0']} {c['cy']}\n"
        f"2 PINHOLE {w} {h} {f} {f} {c['cx1']} {c['cy']}\n")
    obs_l = " ".join(f"{xl} {yl} {i + 1}" for i, (xl, yl, _, _, _) in enumerate(pairs))
    obs_r = " ".join(f"{xr} {yr} {i + 1}" for i, (_, _, xr, yr, _) in enumerate(pairs))
    (out / "sparse" / "images.txt").write_text(
        f"1 1 0 0 0 0 0 0 1 left.png\n{obs_l}\n2 1 0 0 0 {-B} 0 0 2 right.png\n{obs_r}\n")
    lines = []
    for i, (xl, yl, _, _, d) in enumerate(pairs):
        z = f * B / (d + c["doffs"])
        x, y = (xl - c["cx0"]) * z / f, (yl - c["cy"]) * z / f
        lines.append(f"{i + 1} {x} {y} {z} 128 128 128 0.5 1 {i} 2 {i}")
    (out / "sparse" / "points3D.txt").write_text("\n".join(lines) + "\n")
    return c, disp


def disparity_scores(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """bad-1 / bad-2 over the pixels with a true disparity (no estimate = bad), the same
    over the estimated ones, and the share estimated; disparities in px, non-finite or
    <= 0 = none."""
    has_truth = np.isfinite(truth)
    has = np.isfinite(estimate) & (estimate > 0) & has_truth
    err = np.abs(np.where(has, estimate, 0) - np.where(has_truth, truth, 0))
    row = {"estimated": round(float(has.sum() / has_truth.sum()), 4)}
    for t in (1, 2):
        bad = has_truth & (~has | (err > t))
        row[f"bad{t}"] = round(float(bad.sum() / has_truth.sum()), 4)
        row[f"bad{t}_estimated"] = round(float((has & (err > t)).sum() / max(has.sum(), 1)), 4)
    return row


def middlebury(out: Path, preset: str) -> int:
    """colmask mvs and StereoSGBM on Motorcycle, one Markdown row each."""
    from colmask.io.depth_maps import depth_map_path, read_array

    ws = out / "motorcycle"
    c, truth = middlebury_workspace(ws)
    f, B = c["f"], c["baseline"]
    ndisp = c["ndisp"]
    z_near, z_far = f * B / (ndisp + c["doffs"]), f * B / c["doffs"]
    env = dict(os.environ, COLMASK_PROGRESS="0")
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "colmask", "mvs", str(ws), "--preset", preset,
                    "--depth-range", f"{z_near:.4f}", f"{z_far:.4f}", "--overwrite"],
                   check=True, env=env)
    rows = []
    seconds = time.perf_counter() - start
    for kind in ("photometric", "geometric"):
        depth = read_array(depth_map_path(ws, "left.png", kind))
        with np.errstate(divide="ignore"):
            disp = np.where(depth > 0, f * B / depth - c["doffs"], np.nan)
        rows.append((f"colmask mvs `{preset}`, {kind} map", disparity_scores(disp, truth),
                     seconds))
    left, right = (cv2.imread(str(ws / "images" / n), cv2.IMREAD_GRAYSCALE)
                   for n in ("left.png", "right.png"))
    block = 5
    num = int(np.ceil(ndisp / 16) * 16)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=block,
                                 P1=8 * block**2, P2=32 * block**2, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    start = time.perf_counter()
    raw = sgbm.compute(left, right).astype(np.float32) / 16
    seconds = time.perf_counter() - start
    rows.append((f"OpenCV StereoSGBM (block {block}, {num} disparities, 3-way)",
                 disparity_scores(np.where(raw >= 0, raw, np.nan), truth), seconds))
    print(f"Middlebury 2014 Motorcycle, quarter resolution ({truth.shape[1]} x "
          f"{truth.shape[0]}), left view, {int(np.isfinite(truth).sum())} pixels with a "
          "true disparity")
    print("| method | bad-1 | bad-2 | bad-1, estimated | bad-2, estimated | estimated | s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label, r, sec in rows:
        print(f"| {label} | {r['bad1']} | {r['bad2']} | {r['bad1_estimated']} | "
              f"{r['bad2_estimated']} | {r['estimated']} | {sec:.1f} |")
    (out / "middlebury.json").write_text(json.dumps(
        [{"method": label, **r, "seconds": round(sec, 1)} for label, r, sec in rows],
        indent=2) + "\n")
    return 0


def resized(src: Path, out: Path, size: int) -> str:
    """Write the photos of ``src`` at longest side ``size`` into ``out``; returns the
    scaled intrinsics as colmask's ``--camera-params`` (fx,fy,cx,cy)."""
    out.mkdir(parents=True, exist_ok=True)
    scale = None
    for path in sorted(src.glob("*.JPG")):
        image = cv2.imread(str(path))
        if image is None:
            raise SystemExit(f"cannot read {path}")
        h, w = image.shape[:2]
        scale = size / max(h, w)
        target = out / path.name
        if not target.is_file():
            small = cv2.resize(image, (round(w * scale), round(h * scale)),
                               interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(target), small, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if scale is None:
        raise SystemExit(f"no photos in {src}")
    K = np.loadtxt(src / "K.txt")
    return ",".join(f"{v * scale:.4f}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--data", type=Path, default=DATA, help="the sceaux image folder")
    parser.add_argument("--size", type=int, default=1000, help="longest side, px")
    parser.add_argument("--mvs-preset", default="fast")
    parser.add_argument("--segmenter", default="geometry", help="colmask run --segmenter")
    parser.add_argument("--middlebury", action="store_true",
                        help="Middlebury Motorcycle against StereoSGBM instead of Sceaux")
    args = parser.parse_args()
    if args.middlebury:
        return middlebury(args.out, args.mvs_preset)

    params = resized(args.data, args.out / "images", args.size)
    work = args.out / f"run-{args.mvs_preset}-{args.segmenter}"
    env = dict(os.environ, COLMASK_PROGRESS="0")
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "colmask", "run", str(args.out / "images"),
                    "-o", str(work), "--mvs-preset", args.mvs_preset, "--segmenter", args.segmenter,
                    "--camera-model", "PINHOLE", "--camera-params", params], check=True, env=env)
    wall = time.perf_counter() - start

    import pycolmap

    from colmask.dense.fusion import FusionOptions, fuse

    dense = work / "sfm" / "dense"
    run = json.loads((work / "run_report.json").read_text())
    mvs = json.loads((dense / "mvs_report.json").read_text())
    fused = json.loads((work / "fuse_report.json").read_text())["points"]
    plain = fuse(dense, args.out / "no-dynamic" / "cloud.ply", masks_dir=dense / "masks",
                 options=FusionOptions(dynamic=False), overwrite=True)
    no_dynamic = json.loads((plain.parent / "fuse_report.json").read_text())["points"]
    options = pycolmap.StereoFusionOptions()
    options.mask_path = str(dense / "masks")
    options.num_threads = 2
    colmap_ply = args.out / "colmap" / "fused.ply"
    colmap_ply.parent.mkdir(parents=True, exist_ok=True)
    colmap = len(pycolmap.stereo_fusion(str(colmap_ply), str(dense), options=options,
                                        output_type="PLY").points3D)
    share = json.loads((work / "masks" / "masks_report.json").read_text())["mean_foreground_ratio"]
    valid = np.mean([v["valid_ratio"] for v in mvs["per_image"].values()])
    print("| size | MVS preset | segmenter | registered | occluder share | valid depth | fused | "
          "fused, no dynamic test | COLMAP fusion | depth s/image | total s | wall s |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    print(f"| {args.size} | {args.mvs_preset} | {args.segmenter} | "
          f"{run['registered_images']}/{run['images']} | {share:.3f} | {valid:.3f} | "
          f"{fused} | {no_dynamic} | {colmap} | "
          f"{mvs['seconds_per_image']} | {run['seconds']['total']} | {wall:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
