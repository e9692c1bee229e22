"""What ``geometry-objects``' exclusive default costs a rig: the crane renders with a
detector box accepted in every image, away from the hook.

    python benchmarks/bench_stay.py --data OUT --weights W/yolov3-tiny.weights [--seed 1]

The detector is stood in for by one that boxes a "truck" in the bottom-left corner of
every image (60 x 40 px at 640 x 360, scaled with the image; ``support`` 0, so that it is
accepted), so every image is exclusive. Three segmenters per render: ``geometry`` (what
the union keeps), ``geometry-objects`` as it ships (the regions that stay put are kept)
and ``rig_radius=0`` (exclusive alone). Occluder mIoU of the segmenters' raw masks against
``gt/masks``, the border (``gt/camera_mask.png``) and the box with GrabCut's margin around
it left out; the temporal vote is off in both (``temporal_radius=0``: it decides only
around the box). Seed 0 is the tuning split, seed 1 held out (``bench_masks.py --suite``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))


def miou(found: list[np.ndarray], truth: list[np.ndarray], ignore: np.ndarray) -> float:
    scores = []
    for f, t in zip(found, truth, strict=True):
        f, t = f & ~ignore, t & ~ignore
        union = (f | t).sum()
        scores.append((f & t).sum() / union if union else 1.0)
    return float(np.mean(scores))


def run(sequence, weights: Path, truck: np.ndarray, **options) -> tuple[list, int]:
    """``geometry-objects``' raw masks on ``sequence`` with ``truck`` [1 x 4] px accepted in
    every image, and the pixels it kept for staying put."""
    from colmask.masks.segmenters.geometry.objects import GeometryObjectsSegmenter

    segmenter = GeometryObjectsSegmenter(checkpoint=weights, device="cpu", support=0.0,
                                         temporal_radius=0, **options)
    segmenter.detector.detect = lambda image: (truck, np.ones(1, np.float32),
                                               np.array([7]))  # COCO "truck"
    masks = [r.occluder for r in segmenter.segment(sequence)]
    return masks, segmenter.report()["objects"].get("rig_kept_px", 0)


def main() -> None:
    import bench_masks

    from colmask.images import list_images
    from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="render cache folder")
    parser.add_argument("--weights", type=Path, required=True, help="yolov3-tiny.weights")
    parser.add_argument("--seed", type=int, default=0, help="0: tuning split, 1: held out")
    args = parser.parse_args()
    print("| render | geometry (union) | exclusive, what stays put kept (default) | "
          "exclusive alone | kept px |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for preset in bench_masks.SYNTH_PRESETS:
        seq = bench_masks.synth_case(args.data, preset, args.seed)
        sequence = list_images(seq / "images")
        w, h = sequence.size
        sx, sy = w / 640, h / 360
        truck = np.array([[0.0, h - 40 * sy, 60 * sx, h]], np.float32)
        ignore = cv2.imread(str(seq / "gt" / "camera_mask.png"), cv2.IMREAD_GRAYSCALE) == 0
        ignore[int(h - 50 * sy):, :int(70 * sx)] = True
        truth = [cv2.imread(str(seq / "gt" / "masks" / f"{name}.png"),
                            cv2.IMREAD_GRAYSCALE) == 0 for name in sequence.names]
        plain = [r.occluder for r in GeometrySegmenter().segment(sequence)]
        kept, px = run(sequence, args.weights, truck)
        dropped, _ = run(sequence, args.weights, truck, rig_radius=0)
        print(f"| {preset} seed {args.seed} | {miou(plain, truth, ignore):.3f} | "
              f"{miou(kept, truth, ignore):.3f} | {miou(dropped, truth, ignore):.3f} | {px} |",
              flush=True)


if __name__ == "__main__":
    main()
