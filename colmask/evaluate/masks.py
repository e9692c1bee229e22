"""Occluder-mask quality against ground truth (``colmask eval masks``; the paper's Table 2).

Every metric is on the **occluder** class. Masks on disk are validity masks
(COLMAP polarity, 0 = invalid), so an occluder pixel is a 0 pixel of PRED or GT.
An optional ignore mask (same polarity) excludes its 0 pixels everywhere.

Per image, with TP, FP, FN, TN counted over the evaluated pixels:

- IoU = TP / (TP + FP + FN), Dice = 2 TP / (2 TP + FP + FN),
  precision = TP / (TP + FP), recall = TP / (TP + FN).
- Empty cases (a denominator of 0) are defined, never NaN: when GT and PRED are
  both empty the image is a perfect negative, every metric = 1; precision with
  an empty PRED but a non-empty GT = 1 (no false claim was made) while recall,
  IoU and Dice are 0; recall with an empty GT but a non-empty PRED = 1 (nothing
  was missed) while precision, IoU and Dice are 0.

``mIoU``, ``mDice``, ``mPrecision``, ``mRecall`` are the means over images;
``micro_IoU`` pools TP/FP/FN over all images first (1 when both are empty
everywhere); ``pixel_accuracy`` = (TP + TN) / evaluated pixels, pooled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from colmask.errors import ColmaskError
from colmask.images import IMAGE_SUFFIXES, natural_key
from colmask.io.mask_files import read_mask

METRIC_KEYS = ("mIoU", "mDice", "mPrecision", "mRecall", "micro_IoU", "pixel_accuracy", "n_images")


@dataclass(frozen=True)
class Counts:
    """Confusion counts of one image on the occluder class, px."""

    tp: int
    fp: int
    fn: int
    tn: int

    def metrics(self) -> dict[str, float]:
        """IoU, Dice, precision, recall with the empty cases of the module docstring."""
        tp, fp, fn = self.tp, self.fp, self.fn
        if tp + fp + fn == 0:  # both empty: a correct "no occluder here"
            return {"IoU": 1.0, "Dice": 1.0, "precision": 1.0, "recall": 1.0}
        return {
            "IoU": tp / (tp + fp + fn),
            "Dice": 2 * tp / (2 * tp + fp + fn),
            "precision": tp / (tp + fp) if tp + fp else 1.0,
            "recall": tp / (tp + fn) if tp + fn else 1.0,
        }


def confusion(pred: np.ndarray, gt: np.ndarray, ignore: np.ndarray | None = None) -> Counts:
    """Counts for occluder masks ``pred``, ``gt``: [H x W] bool, True = occluder.

    ``ignore``: [H x W] bool, True = excluded from every count.
    """
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be the same [H x W]")
    keep = np.ones_like(gt, bool) if ignore is None else ~ignore
    if keep.shape != gt.shape:
        raise ValueError(f"ignore mask {keep.shape} differs from gt {gt.shape}")
    p, g = pred & keep, gt & keep
    tp = int(np.count_nonzero(p & g))
    fp = int(np.count_nonzero(p)) - tp
    fn = int(np.count_nonzero(g)) - tp
    tn = int(np.count_nonzero(keep)) - tp - fp - fn
    return Counts(tp, fp, fn, tn)


def summarize(counts: list[Counts]) -> dict[str, Any]:
    """The CONTRACTS metrics (``METRIC_KEYS``) over a list of per-image counts."""
    if not counts:
        raise ColmaskError("no images to evaluate")
    per_image = [c.metrics() for c in counts]
    tp, fp, fn = (sum(getattr(c, k) for c in counts) for k in ("tp", "fp", "fn"))
    total = sum(c.tp + c.fp + c.fn + c.tn for c in counts)
    return {
        "mIoU": float(np.mean([m["IoU"] for m in per_image])),
        "mDice": float(np.mean([m["Dice"] for m in per_image])),
        "mPrecision": float(np.mean([m["precision"] for m in per_image])),
        "mRecall": float(np.mean([m["recall"] for m in per_image])),
        "micro_IoU": tp / (tp + fp + fn) if tp + fp + fn else 1.0,
        "pixel_accuracy": (total - fp - fn) / total if total else 1.0,
        "n_images": len(counts),
    }


def _mask_files(folder: Path) -> dict[str, Path]:
    """Mask files under ``folder`` by relative name, without ``camera_mask.png``."""
    if not folder.is_dir():
        raise ColmaskError(f"mask folder not found: {folder}")
    found = {
        p.relative_to(folder).as_posix(): p
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
    }
    found.pop("camera_mask.png", None)
    return dict(sorted(found.items(), key=lambda kv: natural_key(kv[0])))


def evaluate(
    pred_dir: str | Path, gt_dir: str | Path, ignore: str | Path | None = None
) -> dict[str, Any]:
    """Compare every GT mask with the PRED mask of the same name (COLMAP polarity on disk).

    A GT mask without a PRED mask is an error naming it; extra PRED masks are
    ignored (a GT subset, like the paper's 25 annotated frames, is the norm).
    ``ignore``: one mask file whose 0 pixels are excluded from every image.
    Returns the ``METRIC_KEYS`` dict plus ``per_image`` (name -> IoU, Dice, ...).
    """
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    gts = _mask_files(gt_dir)
    if not gts:
        raise ColmaskError(f"no mask files in {gt_dir}")
    preds = _mask_files(pred_dir)
    missing = [name for name in gts if name not in preds]
    if missing:
        raise ColmaskError(
            f"{len(missing)} ground-truth mask(s) have no prediction in {pred_dir}, "
            f"e.g. {missing[0]}"
        )
    ignore_px = ~read_mask(ignore) if ignore is not None else None
    counts, per_image = [], {}
    for name, gt_path in gts.items():
        gt = ~read_mask(gt_path)
        size = (gt.shape[1], gt.shape[0])
        pred = ~read_mask(preds[name], size)
        if ignore_px is not None and ignore_px.shape != gt.shape:
            raise ColmaskError(
                f"ignore mask {ignore} is {ignore_px.shape[1]}x{ignore_px.shape[0]} "
                f"but {gt_path} is {size[0]}x{size[1]}"
            )
        c = confusion(pred, gt, ignore_px)
        counts.append(c)
        per_image[name] = {k: round(v, 6) for k, v in c.metrics().items()}
    return {**summarize(counts), "per_image": per_image}
