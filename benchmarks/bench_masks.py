"""Occluder-mask benchmark of the ``geometry`` segmenter (docs/benchmarks.md).

    python benchmarks/bench_masks.py [--data DIR] [--datasets crane-easy,crane-hard,crane-traffic]

For every synthetic sequence (rendered once into ``--data``, seed 0) and every
variant, runs the whole mask stage (``colmask.masks.generate``: segmenter,
screening, border merge) and scores the written masks against ``gt/masks``:

- ``final``: the validity masks as COLMAP gets them (border included), the
  number ``colmask eval masks OUT GT`` prints;
- ``occluder``: the same with the border excluded (``--ignore gt/camera_mask.png``),
  i.e. the occluder alone.

Variants: the ``paper`` and ``fast`` presets, the no-grid ablation (paper
Table 6) and the paper preset without the second (stillness) cue. Then the
speed of both presets on 1882 x 1056 frames (the paper's Scene B size): wall
and process CPU seconds per image, with the load average, since the machine
may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

VARIANTS = {
    "paper": ("paper", {}),
    "fast": ("fast", {}),
    "paper-no-grid": ("paper", {"grid": False}),
    "paper-no-cue": ("paper", {"stationary_cue": False}),
}


def dataset(data: Path, preset: str, frames: int | None = None, size=None) -> Path:
    from colmask.synth import generate

    name = preset + (f"-{frames}f" if frames else "") + (f"-{size[0]}x{size[1]}" if size else "")
    out = data / name
    if not (out / "gt" / "masks").is_dir():
        generate(out, preset=preset, seed=0, frames=frames, size=size, overwrite=True)
    return out


def run_variant(seq: Path, preset: str, options: dict, work: Path) -> dict:
    from colmask.evaluation.masks import evaluate
    from colmask.masks import generate

    start = time.perf_counter()
    out = generate(seq / "images", work, segmenter="geometry", segmenter_options=options,
                   preset=preset, overwrite=True)
    seconds = time.perf_counter() - start
    report = json.loads((out / "masks_report.json").read_text())
    prompts = json.loads((out / "prompts.json").read_text())
    final = evaluate(out, seq / "gt" / "masks")
    occluder = evaluate(out, seq / "gt" / "masks", ignore=seq / "gt" / "camera_mask.png")
    images = prompts["images"]
    return {
        "final": {k: final[k] for k in ("mIoU", "mDice", "mRecall", "mPrecision", "micro_IoU")},
        "occluder": {k: occluder[k] for k in ("mIoU", "mDice", "mRecall", "mPrecision")},
        "prompts": sum(len(p["prompts"]) for p in images),
        "raw_foreground_ratio": sum(p["raw_foreground_ratio"] for p in images) / len(images),
        "accepted_masks": report["screening"].get("accepted", 0),
        "images": len(images),
        "s_per_image": seconds / len(images),
    }


def speed(seq: Path, preset: str) -> dict:
    from colmask.images import list_images
    from colmask.segmenters.geometry import GeometrySegmenter

    sequence = list_images(seq / "images")
    seg = GeometrySegmenter(preset=preset)
    wall, cpu = time.perf_counter(), time.process_time()
    n = sum(1 for _ in seg.segment(sequence))
    return {
        "wall_s_per_image": (time.perf_counter() - wall) / n,
        "cpu_s_per_image": (time.process_time() - cpu) / n,
        "load_average": os.getloadavg()[0],
        "size": sequence.size,
    }


def davis(folder: Path) -> dict:
    """The geometry segmenter's raw occluders against DAVIS objects (gt: 255 = object)."""
    import cv2

    from colmask.evaluation.masks import confusion, summarize
    from colmask.images import list_images
    from colmask.segmenters.geometry import GeometrySegmenter

    sequence = list_images(folder / "images")
    counts = []
    for result in GeometrySegmenter().segment(sequence):
        stem = Path(sequence.names[result.index]).stem
        gt = cv2.imread(str(folder / "gt" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
        counts.append(confusion(result.occluder, gt))
    return summarize(counts)


def figure(images: Path, index: int, out: Path, context: int = 5) -> Path:
    """Frame ``index``: raw outliers (red), prompts (blue rings), geometry mask (tint)."""
    import dataclasses

    import cv2
    import numpy as np

    from colmask.images import list_images
    from colmask.segmenters.geometry import GeometrySegmenter

    sequence = list_images(images)
    lo, hi = max(0, index - context), min(len(sequence), index + context + 1)
    sequence = dataclasses.replace(
        sequence, names=sequence.names[lo:hi], sizes=sequence.sizes[lo:hi]
    )
    seg = GeometrySegmenter()
    for result in seg.segment(sequence):
        if result.index == index - lo:
            break
    image = cv2.cvtColor(sequence.read(index - lo), cv2.COLOR_RGB2BGR)
    tinted = image.copy()
    tinted[result.occluder] = (0.45 * tinted[result.occluder] + (0, 0, 140)).astype(np.uint8)
    scale = max(1, round(image.shape[1] / 640))
    for x, y in np.asarray(seg._last_outliers):
        cv2.circle(tinted, (int(x), int(y)), scale, (0, 0, 255), -1)
    for x, y in result.prompts:
        cv2.circle(tinted, (int(x), int(y)), 6 * scale, (255, 160, 0), 2 * scale)
    cv2.imwrite(str(out), np.hstack([image, tinted]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "colmask-bench")
    parser.add_argument("--datasets", default="crane-easy,crane-hard,crane-traffic")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--speed-frames", type=int, default=8)
    parser.add_argument("--json", type=Path, help="also write every number here")
    parser.add_argument("--no-davis", dest="davis", action="store_false",
                        help="skip ../shared/data/davis (real footage, moving objects)")
    parser.add_argument("--figures", type=Path, help="write prompt figures here and stop")
    args = parser.parse_args()
    os.environ.setdefault("COLMASK_PROGRESS", "0")
    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        for name, index in (("crane-easy", 30), ("crane-hard", 30)):
            figure(dataset(args.data, name) / "images", index,
                   args.figures / f"prompts_{name.replace('-', '_')}.png")
        soapbox = Path(__file__).resolve().parents[2] / "shared/data/davis/soapbox/images"
        if soapbox.is_dir():
            figure(soapbox, 40, args.figures / "prompts_davis_soapbox.png")
        return
    results: dict = {}
    for name in [n for n in args.datasets.split(",") if n]:
        seq = dataset(args.data, name)
        for variant in args.variants.split(","):
            preset, options = VARIANTS[variant]
            r = run_variant(seq, preset, options, args.data / "out" / f"{name}-{variant}")
            results[f"{name} / {variant}"] = r
            f, o = r["final"], r["occluder"]
            print(f"{name:11s} {variant:18s} final mIoU {f['mIoU']:.3f} mRecall {f['mRecall']:.3f}"
                  f" | occluder mIoU {o['mIoU']:.3f} mDice {o['mDice']:.3f} mRecall "
                  f"{o['mRecall']:.3f} mPrec {o['mPrecision']:.3f} | prompts {r['prompts']}"
                  f" raw fg {r['raw_foreground_ratio']:.3f} accepted {r['accepted_masks']}/"
                  f"{r['images']} | {r['s_per_image']:.2f} s/img", flush=True)
    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "davis"
    for folder in sorted(shared.glob("*")) if args.davis else []:
        d = davis(folder)
        results[f"davis / {folder.name}"] = d
        print(f"davis {folder.name:13s} paper  mIoU {d['mIoU']:.3f} mRecall {d['mRecall']:.3f} "
              f"mPrec {d['mPrecision']:.3f} ({d['n_images']} frames)", flush=True)
    for preset in ("paper", "fast") if args.speed_frames > 0 else ():
        big = dataset(args.data, "crane-easy", frames=args.speed_frames, size=(1882, 1056))
        s = speed(big, preset)
        results[f"speed / {preset}"] = s
        print(f"speed {preset:5s} {s['size'][0]}x{s['size'][1]}: {s['wall_s_per_image']:.2f} s/img "
              f"wall, {s['cpu_s_per_image']:.2f} CPU-s/img (load average {s['load_average']:.1f})")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
