"""The ``yolo-box`` baseline with the real YOLOv3-tiny COCO weights on DAVIS (docs/benchmarks.md).

    bash benchmarks/get_yolov3_tiny.sh DIR
    python benchmarks/bench_yolo_box.py --weights DIR [--split held-out|tune|all]
        [--classes all,person,car,truck,bus,motorbike] [--step 1] [--json OUT]

Per sequence and class set, the whole mask stage (``colmask.masks.generate.generate``: boxes,
screening, border) scored against the DAVIS object (gt: 255 = object), in the same way
as ``bench_masks.py --suite`` scores ``geometry``'s raw occluders: ``raw`` = the filled
boxes before screening, ``final`` = what COLMAP gets (a rejected mask masks nothing).
``--step N`` keeps every N-th frame. Speed: wall seconds per image of the segmenter,
with the load average, as the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def score(folder: Path, weights: Path, classes: str | None, work: Path, step: int) -> dict:
    import cv2
    import numpy as np

    from colmask.evaluate.masks import confusion, summarize
    from colmask.io.mask_files import read_mask
    from colmask.masks.generate import generate
    from colmask.masks.segmenters.yolo_box import fill_boxes

    images = work / "images"
    if images.exists():
        shutil.rmtree(images)
    images.mkdir(parents=True)
    for path in sorted((folder / "images").glob("*.jpg"))[::step]:
        os.symlink(path, images / path.name)
    options = {"checkpoint": weights / "yolov3-tiny.weights", "device": "cpu"}
    if classes:
        options["classes"] = classes
    start = time.perf_counter()
    out = generate(images, work / "masks", segmenter="yolo-box", segmenter_options=options,
                   overwrite=True)
    seconds = time.perf_counter() - start
    report = json.loads((out / "masks_report.json").read_text())
    prompts = json.loads((out / "prompts.json").read_text())["images"]
    raw, final = [], []
    for entry in prompts:
        stem = Path(entry["image"]).stem
        gt = cv2.imread(str(folder / "gt" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 127
        raw.append(confusion(fill_boxes(np.array(entry["boxes"]), gt.shape), gt))
        final.append(confusion(~read_mask(out / f"{entry['image']}.png"), gt))
    r, f = summarize(raw), summarize(final)
    return {"images": len(prompts), "raw_mIoU": r["mIoU"], "raw_mRecall": r["mRecall"],
            "raw_mPrecision": r["mPrecision"], "final_mIoU": f["mIoU"],
            "final_mRecall": f["mRecall"], "screening": report["screening"],
            "s_per_image": report["seconds"]["segmentation"] / len(prompts),
            "stage_s_per_image": seconds / len(prompts), "load_average": os.getloadavg()[0]}


def main() -> None:
    import mask_data

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, required=True,
                        help="folder from benchmarks/get_yolov3_tiny.sh")
    parser.add_argument("--split", choices=("tune", "held-out", "all"), default="held-out")
    parser.add_argument("--only", default="", help="comma-separated sequence names")
    parser.add_argument("--classes", default="all;person,car,truck,bus,motorbike",
                        help="class sets separated by ';' ('all' = every COCO class)")
    parser.add_argument("--step", type=int, default=1)
    parser.add_argument("--work", type=Path,
                        default=Path(tempfile.gettempdir()) / "colmask-bench-yolo")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    os.environ.setdefault("COLMASK_PROGRESS", "0")
    import warnings

    warnings.simplefilter("ignore")
    root = mask_data.data_root()
    if root is None:
        raise SystemExit("no real data: set COLMASK_DATA")
    names = {"tune": mask_data.DAVIS_TUNE, "held-out": mask_data.DAVIS_HELD_OUT,
             "all": mask_data.DAVIS_TUNE + mask_data.DAVIS_HELD_OUT}[args.split]
    if args.only:
        names = [n for n in names if n in args.only.split(",")]
    rows = []
    print("| sequence | classes | images | raw mIoU | raw mRecall | raw mPrecision | final mIoU |"
          " rejected | s/image |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for classes in args.classes.split(";"):
        for name in names:
            folder = root / "davis" / name
            r = score(folder, args.weights, None if classes == "all" else classes,
                      args.work / name, args.step)
            rejected = sum(v for k, v in r["screening"].items() if k != "accepted")
            rows.append({"sequence": name, "classes": classes, **r})
            print(f"| {name} | {classes} | {r['images']} | {r['raw_mIoU']:.3f} | "
                  f"{r['raw_mRecall']:.3f} | {r['raw_mPrecision']:.3f} | {r['final_mIoU']:.3f} |"
                  f" {rejected} | {r['s_per_image']:.2f} |", flush=True)
        part = [r for r in rows if r["classes"] == classes]
        print(f"| mean | {classes} | {sum(r['images'] for r in part)} | "
              f"{sum(r['raw_mIoU'] for r in part) / len(part):.3f} | | | "
              f"{sum(r['final_mIoU'] for r in part) / len(part):.3f} | | |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
