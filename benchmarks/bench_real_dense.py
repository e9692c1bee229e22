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
fuses again. ``--side-by-side default,paper --openmvs-bin DIR`` then runs ``colmask mvs``
+ ``colmask fuse`` with each MVS preset and OpenMVS (InterfaceCOLMAP + DensifyPointCloud,
full resolution; a build of the user's, never shipped here) one after the other on copies
of the run's undistorted workspace, and prints wall seconds, points and each colmask
cloud's agreement with OpenMVS's (precision / recall at 0.5 % of the diagonal of its box).

    python benchmarks/bench_real_dense.py -o /tmp/middlebury --middlebury --mvs-preset default

``--middlebury`` instead measures depth against ground truth on two-view pairs: Middlebury
2014 Motorcycle (Scharstein et al., GCPR 2014), the quarter-resolution rectified pair
(741 x 500) with its left disparity map that scikit-image ships
(``skimage.data.stereo_motorcycle``), and the 2001 / 2003 pairs of ``PAIRS`` found in
``--pairs`` (default ``$COLMASK_DATA/middlebury``; ``TUNING`` names the tuning split, the
rest is held out). Each becomes a two-view workspace (its calibration, or ``UNCALIBRATED``;
sparse points from SIFT matches on the rectified rows); ``colmask mvs`` gets the depth
range of disparities 0.5 ... ``ndisp`` (as SGBM gets ``numDisparities``), and OpenCV's
StereoSGBM runs in the same run. Prints bad-2 (share of the pixels with a ground truth
whose disparity is off by more than 2 px; a pixel without an estimate counts as bad), the
same over the pixels the right view sees, bad-1, bad-2 over the estimated pixels only,
the share estimated, and seconds; ``OUT/middlebury.json`` holds every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

#: the sceaux photos in the real data folder ($COLMASK_DATA); --data names another folder
DATA = Path(os.environ.get("COLMASK_DATA", ".")) / "sceaux" / "images"
#: the Middlebury 2001 / 2003 pairs (``PAIRS``) in the real data folder
PAIRS_DIR = Path(os.environ.get("COLMASK_DATA", ".")) / "middlebury"

#: Motorcycle's calib.txt (Middlebury 2014, full resolution, px and mm), and the scale of the
#: quarter-resolution pair in scikit-image
MOTORCYCLE = {"f": 3979.911, "cx0": 1244.772, "cx1": 1369.115, "cy": 1019.507,
              "baseline_mm": 193.001, "ndisp": 280, "scale": 0.25}


#: the Middlebury 2001 / 2003 pairs read from ``--pairs`` (``DIR/NAME/left.png, right.png,
#: disp.png|pgm``, the files im2 / im6 / disp2 of the official quarter-size archives, im3 /
#: im4 / disp3 for Tsukuba): grey level per px of disparity, and the disparity search range
PAIRS = {"tsukuba": {"scale": 16, "ndisp": 16}, "venus": {"scale": 8, "ndisp": 32},
         "teddy": {"scale": 4, "ndisp": 64}, "cones": {"scale": 4, "ndisp": 64}}
#: tuning split: only these pairs may guide a change; the rest (Motorcycle, the issue's
#: target, among them) are held out (docs/benchmarks.md, "Real photographs")
TUNING = ("teddy", "venus")
#: focal length (x the image width) and baseline (m) given to a pair without a calibration
#: (z = f B / d): any pair works, as a view's angle is d / f; half the width keeps the
#: smallest pair (Tsukuba) above view selection's 1 degree
UNCALIBRATED = {"f": 0.5, "baseline": 0.1}


def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Motorcycle (left, right, true left disparity, calibration) from scikit-image."""
    from skimage.data import stereo_motorcycle

    left, right, disp = stereo_motorcycle()
    c = {k: v * MOTORCYCLE["scale"] for k, v in MOTORCYCLE.items() if k not in ("baseline_mm",
                                                                               "scale")}
    c["baseline"] = MOTORCYCLE["baseline_mm"] / 1000
    c["doffs"] = c["cx1"] - c["cx0"]
    return left, right, disp, c


def folder_pair(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A pair of ``PAIRS`` from its folder, as ``motorcycle`` returns it (0 = unknown)."""
    meta = PAIRS[folder.name]
    left, right = (cv2.cvtColor(cv2.imread(str(folder / n)), cv2.COLOR_BGR2RGB)
                   for n in ("left.png", "right.png"))
    found = sorted(folder.glob("disp.*"))
    if not found:
        raise SystemExit(f"{folder}: no disp.png or disp.pgm")
    raw = cv2.imread(str(found[0]), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    disp = np.where(raw > 0, raw / meta["scale"], np.inf)
    h, w = disp.shape
    c = {"f": UNCALIBRATED["f"] * w, "cx0": w / 2, "cx1": w / 2, "cy": h / 2, "doffs": 0.0,
         "baseline": UNCALIBRATED["baseline"], "ndisp": meta["ndisp"]}
    return left, right, disp, c


def middlebury_workspace(out: Path, left: np.ndarray, right: np.ndarray, c: dict) -> None:
    """A rectified pair as a COLMAP undistorted workspace (text model, m): true
    calibration, sparse points from SIFT matches on the same rows."""
    h, w = left.shape[:2]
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


def occluded(truth: np.ndarray) -> np.ndarray:
    """Left-view pixels the right view cannot see, from the true disparity: off its left
    edge, or hidden behind a nearer pixel further right on the row (its x - d falls at or
    beyond the running minimum of x' - d' over x' > x). Unknown disparities occlude
    nothing."""
    h, w = truth.shape
    known = np.isfinite(truth)
    target = np.where(known, np.arange(w)[None, :] - np.where(known, truth, 0), np.inf)
    hidden = np.zeros((h, w), bool)
    nearest = np.full(h, np.inf)
    for x in range(w - 1, -1, -1):
        hidden[:, x] = target[:, x] >= nearest - 0.5
        nearest = np.minimum(nearest, target[:, x])
    return known & (hidden | (target < 0))


def disparity_scores(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """bad-1 / bad-2 over the pixels with a true disparity (no estimate = bad), the same
    over the estimated ones and over the pixels the right view sees (Middlebury's
    'nonocc'), and the share estimated; disparities in px, non-finite or <= 0 = none."""
    has_truth = np.isfinite(truth)
    has = np.isfinite(estimate) & (estimate > 0) & has_truth
    err = np.abs(np.where(has, estimate, 0) - np.where(has_truth, truth, 0))
    seen = has_truth & ~occluded(truth)
    row = {"estimated": round(float(has.sum() / has_truth.sum()), 4)}
    for t in (1, 2):
        bad = has_truth & (~has | (err > t))
        row[f"bad{t}"] = round(float(bad.sum() / has_truth.sum()), 4)
        row[f"bad{t}_estimated"] = round(float((has & (err > t)).sum() / max(has.sum(), 1)), 4)
        row[f"bad{t}_nonocc"] = round(float((bad & seen).sum() / seen.sum()), 4)
    return row


def sgbm(ws: Path, ndisp: float) -> tuple[np.ndarray, float, str]:
    """OpenCV StereoSGBM's left disparity (px, NaN = none), its seconds and its label."""
    left, right = (cv2.imread(str(ws / "images" / n), cv2.IMREAD_GRAYSCALE)
                   for n in ("left.png", "right.png"))
    block = 5
    num = int(np.ceil(ndisp / 16) * 16)
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=block,
                                    P1=8 * block**2, P2=32 * block**2, disp12MaxDiff=1,
                                    uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    start = time.perf_counter()
    raw = matcher.compute(left, right).astype(np.float32) / 16
    seconds = time.perf_counter() - start
    return (np.where(raw >= 0, raw, np.nan), seconds,
            f"OpenCV StereoSGBM (block {block}, {num} disparities, 3-way)")


def middlebury(out: Path, preset: str, pairs_dir: Path | None, only: list[str] | None,
               options: list[str]) -> int:
    """colmask mvs and StereoSGBM on Motorcycle and the pairs of ``pairs_dir``: one
    Markdown row per pair and method, the tuning / held-out role named."""
    from colmask.io.depth_maps import depth_map_path, read_array

    cases = [("motorcycle", motorcycle)]
    if pairs_dir is not None:
        cases += [(n, lambda n=n: folder_pair(pairs_dir / n)) for n in PAIRS
                  if (pairs_dir / n).is_dir()]
    if only:
        cases = [case for case in cases if case[0] in only]
    env = dict(os.environ, COLMASK_PROGRESS="0")
    extra = [a for o in options for a in ("--option", o)]
    rows = []
    for name, load in cases:
        left, right, truth, c = load()
        ws = out / name
        middlebury_workspace(ws, left, right, c)
        f, B = c["f"], c["baseline"]
        # colmask searches the depths of SGBM's disparities 0.5 ... ndisp
        z_near = f * B / (c["ndisp"] + c["doffs"])
        z_far = f * B / (c["doffs"] + 0.5)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "colmask", "mvs", str(ws), "--preset", preset,
                        "--depth-range", f"{z_near:.5f}", f"{z_far:.5f}", "--overwrite",
                        *extra], check=True, env=env, stdout=subprocess.DEVNULL)
        seconds = time.perf_counter() - start
        role = "tuning" if name in TUNING else "held out"
        for kind in ("photometric", "geometric"):
            depth = read_array(depth_map_path(ws, "left.png", kind))
            with np.errstate(divide="ignore"):
                disp = np.where(depth > 0, f * B / depth - c["doffs"], np.nan)
            rows.append((name, role, f"colmask `{preset}`, {kind}",
                         disparity_scores(disp, truth), seconds))
        disp, seconds, label = sgbm(ws, c["ndisp"])
        rows.append((name, role, label, disparity_scores(disp, truth), seconds))
    print("| pair (role) | method | bad-2 | bad-2, nonocc | bad-1 | bad-2, estimated | "
          "estimated | s |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, role, label, r, sec in rows:
        print(f"| {name} ({role}) | {label} | {r['bad2']} | {r['bad2_nonocc']} | {r['bad1']} | "
              f"{r['bad2_estimated']} | {r['estimated']} | {sec:.1f} |")
    (out / "middlebury.json").write_text(json.dumps(
        [{"pair": name, "role": role, "method": label, **r, "seconds": round(sec, 1)}
         for name, role, label, r, sec in rows], indent=2) + "\n")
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
    parser.add_argument("--side-by-side", metavar="PRESETS",
                        help="after the run: colmask mvs + fuse with each of these comma-"
                             "separated MVS presets on a copy of its workspace, and OpenMVS "
                             "with --openmvs-bin")
    parser.add_argument("--openmvs-bin", type=Path,
                        help="folder with OpenMVS's InterfaceCOLMAP and DensifyPointCloud")
    parser.add_argument("--middlebury", action="store_true",
                        help="Middlebury pairs against StereoSGBM instead of Sceaux")
    parser.add_argument("--pairs", type=Path, default=PAIRS_DIR if PAIRS_DIR.is_dir() else None,
                        help="folder of Middlebury 2001 / 2003 pairs (default "
                             "$COLMASK_DATA/middlebury when it exists)")
    parser.add_argument("--only", help="comma-separated pair names (motorcycle, " +
                        ", ".join(PAIRS) + ")")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="passed to colmask mvs --option (repeatable)")
    args = parser.parse_args()
    if args.middlebury:
        return middlebury(args.out, args.mvs_preset, args.pairs,
                          args.only.split(",") if args.only else None, args.option)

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
    if args.side_by_side:
        side_by_side(dense, args.out / "side-by-side", args.side_by_side.split(","),
                     args.openmvs_bin, args.size)
    return 0


def agreement(cloud: np.ndarray, reference: np.ndarray) -> dict:
    """Precision / recall / F of ``cloud`` against ``reference`` ([N x 3] points) at 0.5 %
    of the diagonal of the reference's box (its 0.5-99.5 percentiles per axis, so that a
    few stray points do not stretch it): ``evaluate_points``' accuracy and completeness
    with the reference as the ground truth."""
    from colmask.evaluate.dense import evaluate_points

    box = np.percentile(reference, 99.5, 0) - np.percentile(reference, 0.5, 0)
    tau = 0.005 * float(np.linalg.norm(box))
    (row,) = evaluate_points(cloud, reference, tolerances=(tau,))["per_tolerance"]
    return {"precision": row["accuracy"], "recall": row["completeness"], "f": row["f1"]}


def side_by_side(dense: Path, out: Path, presets: list[str], openmvs_bin: Path | None,
                 size: int) -> None:
    """``colmask mvs --preset P`` + ``colmask fuse`` (its default) for each preset, and
    OpenMVS's InterfaceCOLMAP + DensifyPointCloud (full resolution) with ``openmvs_bin``,
    one after the other on copies of one undistorted workspace (``dense``: images, sparse,
    masks): wall seconds, points, and the agreement of each colmask cloud with OpenMVS's."""
    env = dict(os.environ, COLMASK_PROGRESS="0")
    rows = []
    for preset in presets:
        ws = out / f"colmask-{preset}"
        if ws.exists():
            shutil.rmtree(ws)
        ws.mkdir(parents=True)
        for part in ("images", "sparse", "masks"):
            shutil.copytree(dense / part, ws / part)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "colmask", "mvs", str(ws), "--masks",
                        str(ws / "masks"), "--preset", preset], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        middle = time.perf_counter()
        subprocess.run([sys.executable, "-m", "colmask", "fuse", str(ws), "-o",
                        str(ws / "fused.ply"), "--masks", str(ws / "masks")], check=True,
                       env=env, stdout=subprocess.DEVNULL)
        rows.append({"method": f"colmask mvs `{preset}` + fuse", "depth_s": middle - start,
                     "wall_s": time.perf_counter() - start, "cloud": ws / "fused.ply"})
    reference = None
    if openmvs_bin is not None:
        ws = out / "openmvs"
        if ws.exists():
            shutil.rmtree(ws)
        (ws / "colmap" / "sparse").mkdir(parents=True)
        (ws / "colmap" / "images").symlink_to((dense / "images").resolve())
        import pycolmap

        pycolmap.Reconstruction(str(dense / "sparse")).write_text(str(ws / "colmap" / "sparse"))
        start = time.perf_counter()
        for command in (["InterfaceCOLMAP", "-i", "colmap", "-o", "scene.mvs", "--image-folder",
                         "colmap/images"],
                        ["DensifyPointCloud", "scene.mvs", "-w", ".", "--resolution-level", "0"]):
            subprocess.run([str(openmvs_bin / command[0]), *command[1:], "-v", "0"], check=True,
                           cwd=ws, stdout=subprocess.DEVNULL)
        reference = ws / "scene_dense.ply"
        rows.append({"method": "OpenMVS InterfaceCOLMAP + DensifyPointCloud",
                     "wall_s": time.perf_counter() - start, "cloud": reference})
    from colmask.io.ply import read_points

    base = rows[-1]["wall_s"] if reference is not None else None
    ref_points = read_points(reference) if reference is not None else None
    print(f"\nSide by side at {size} px, one run each, in this order; agreement with OpenMVS's "
          "cloud at 0.5 % of its box diagonal")
    print("| method | wall s | x OpenMVS | points | x OpenMVS | precision | recall | F |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        points = read_points(row["cloud"])
        cells = [f"{row['wall_s']:.1f}", "", f"{len(points)}", "", "", "", ""]
        if ref_points is not None:
            cells[1] = f"{row['wall_s'] / base:.2f}"
            cells[3] = f"{len(points) / len(ref_points):.2f}"
            if row["cloud"] != reference:
                agree = agreement(points, ref_points)
                cells[4:] = [f"{agree[k]:.3f}" for k in ("precision", "recall", "f")]
        print(f"| {row['method']} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
