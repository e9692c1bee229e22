"""Dense stage on real photographs, without ground truth: ``../shared/data/sceaux``.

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

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "sceaux" / "images"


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
    args = parser.parse_args()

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
