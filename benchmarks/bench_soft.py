"""Soft masks (``colmask masks --soft``): calibrate the geometry segmenter's anomaly score
into a chance of occluder on the tuning split, and judge it on the held-out split.

    python benchmarks/bench_soft.py --fit          # tuning split: prints SOFT_TABLE
    python benchmarks/bench_soft.py                # held-out split: Brier score and
                                                   # calibration error, soft vs binary

The tuning split is the one of ``bench_masks.py --suite``: crane-easy, crane-hard and
crane-traffic seed 0 and DAVIS soapbox; held out: the presets at seed 1 and the six
crane-easy variants (and DAVIS breakdance, parkour where ``COLMASK_DATA`` holds them).
Pixels of the common border and of ``gt/camera_mask.png`` are left out. Renders are
cached under ``--data`` as ``bench_masks.py`` caches them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

BINS = np.linspace(0.0, 1.0, 21)  # anomaly score bins for the fit, and probability bins


def cases(data: Path, split: str) -> list[tuple[str, Path, Path, Path | None]]:
    """(name, images, gt masks, ignore mask or None) of one split."""
    import bench_masks
    import mask_data

    out = []
    seeds = [0] if split == "tune" else [1]
    for preset in bench_masks.SYNTH_PRESETS:
        for seed in seeds:
            q = bench_masks.synth_case(data, preset, seed)
            out.append((f"{preset} seed {seed}", q / "images", q / "gt" / "masks",
                        q / "gt" / "camera_mask.png"))
    if split != "tune":
        for name, changes in bench_masks.VARIANTS_SYNTH.items():
            q = bench_masks.synth_case(data, "crane-easy", 3, changes,
                                       bench_masks.VARIANT_FRAMES, name)
            out.append((f"variant {name}", q / "images", q / "gt" / "masks",
                        q / "gt" / "camera_mask.png"))
    root = mask_data.data_root()
    davis = ["soapbox"] if split == "tune" else ["breakdance", "parkour"]
    for name in davis if root is not None else []:
        folder = root / "davis" / name
        if (folder / "images").is_dir():
            out.append((f"davis {name}", folder / "images", folder / "gt", None))
    return out


def _gt(gt: Path, name: str) -> np.ndarray:
    """The ground-truth occluder of image ``name`` (COLMAP masks: 0 = occluder; DAVIS
    annotations: non-zero = object), as bool."""
    colmap = gt / f"{name}.png"
    if colmap.is_file():
        return cv2.imread(str(colmap), cv2.IMREAD_GRAYSCALE) == 0
    stem = Path(name).stem
    return cv2.imread(str(gt / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0


def run_case(images: Path, gt: Path, ignore: Path | None, calibrated: bool):
    """Per pixel (of the judged ones): score or probability, inside the mask, occluder."""
    from colmask.images import list_images
    from colmask.masks.generate import border_mask
    from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter

    sequence = list_images(images)
    seg = GeometrySegmenter(soft_calibrated=calibrated)
    border = border_mask(sequence)
    if ignore is not None and ignore.is_file():
        border |= cv2.imread(str(ignore), cv2.IMREAD_GRAYSCALE) == 0
    judged = ~border
    chunks = []
    for result in seg.segment(sequence):
        truth = _gt(gt, sequence.names[result.index])
        p = result.probability if result.probability is not None else \
            result.occluder.astype(np.float32)
        chunks.append((p[judged][::4], result.occluder[judged][::4], truth[judged][::4]))
    return [np.concatenate(c) for c in zip(*chunks, strict=True)]


def fit(rows) -> dict[bool, list[float]]:
    """Occluder share per score knot, inside and outside the mask (monotone, by pooling)."""
    from colmask.masks.segmenters.geometry.soft import SOFT_KNOTS

    score, inside, truth = (np.concatenate(c) for c in zip(*rows, strict=True))
    knots = np.asarray(SOFT_KNOTS)
    table = {}
    for flag in (True, False):
        sel = inside == flag
        # each pixel counts for its two neighbouring knots, linearly (the table's own
        # interpolation), so that the fitted table reproduces the shares it saw
        idx = np.clip(np.searchsorted(knots, score[sel], side="right") - 1, 0, len(knots) - 2)
        t = (score[sel] - knots[idx]) / (knots[idx + 1] - knots[idx])
        w = np.zeros(len(knots))
        y = np.zeros(len(knots))
        np.add.at(w, idx, 1 - t)
        np.add.at(w, idx + 1, t)
        np.add.at(y, idx, (1 - t) * truth[sel])
        np.add.at(y, idx + 1, t * truth[sel])
        share = np.where(w > 0, y / np.maximum(w, 1e-9), np.nan)
        share = np.maximum.accumulate(np.nan_to_num(share, nan=0.0))  # monotone in the score
        table[flag] = [round(float(v), 3) for v in share]
        print(f"{'inside' if flag else 'outside'}: pixels per knot {np.round(w).astype(int)}")
    return table


def judge(p: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Brier score and expected calibration error (10 bins) of probabilities ``p``."""
    brier = float(np.mean((p - truth) ** 2))
    bins = np.clip((p * 10).astype(int), 0, 9)
    ece = 0.0
    for b in range(10):
        sel = bins == b
        if sel.any():
            ece += sel.mean() * abs(p[sel].mean() - truth[sel].mean())
    return {"brier": brier, "ece": ece}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "colmask-bench")
    parser.add_argument("--fit", action="store_true", help="fit SOFT_TABLE on the tuning split")
    parser.add_argument("--only", default="", help="comma-separated case name parts to run")
    args = parser.parse_args()
    only = [o for o in args.only.split(",") if o]
    if args.fit:
        rows = []
        for name, images, gt, ignore in cases(args.data, "tune"):
            rows.append(run_case(images, gt, ignore, calibrated=False))
            print(f"{name}: {len(rows[-1][0])} pixels", flush=True)
        from colmask.masks.segmenters.geometry.soft import SOFT_KNOTS

        table = fit(rows)
        print(f"SOFT_KNOTS = {SOFT_KNOTS}\nSOFT_TABLE = {{\n    True: {tuple(table[True])},"
              f"\n    False: {tuple(table[False])},\n}}")
        return
    print("| case (held-out) | pixels | Brier soft | Brier binary | ECE soft | ECE binary |\n"
          "| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, images, gt, ignore in cases(args.data, "held-out"):
        if only and not any(o in name for o in only):
            continue
        p, inside, truth = run_case(images, gt, ignore, calibrated=True)
        s, b = judge(p, truth), judge(inside.astype(np.float32), truth)
        print(f"| {name} | {len(p)} | {s['brier']:.4f} | {b['brier']:.4f} | {s['ece']:.4f} "
              f"| {b['ece']:.4f} |", flush=True)


if __name__ == "__main__":
    main()
