"""colmask masks -> a YOLO detection dataset, so users can train their own detector.

The paper's YOLOv8s baseline (Appendix B, Table A2) was fine-tuned on 471
SAM2.1 pseudo-labelled frames, split 400/71 with seed 42. This module writes
the same kind of dataset from any colmask mask folder, without Ultralytics:

```
DATASET/images/{train,val}/<name>     copies of the images (subfolders kept)
DATASET/labels/{train,val}/<stem>.txt one ``class cx cy w h`` line per box, normalised
DATASET/data.yaml                     path, train, val, names (Ultralytics format)
DATASET/export_report.json            counts, seed, the split itself
```

A box is the bounding rectangle of one 8-connected occluder component. The
occluder is the invalid part of each mask (0 pixels) minus the common border
(``MASKS/camera_mask.png`` where present), so a black frame never becomes a box.
An image without occluders stays in the dataset with an empty label file (a
background image, which Ultralytics trains on as a negative).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.files import atomic_path, finish_output, prepare_output, write_json, write_text
from colmask.images import list_images
from colmask.io.mask_files import CAMERA_MASK, colmap_mask_name, find_masks, read_mask
from colmask.progress import progress


@dataclass(frozen=True, kw_only=True)
class YoloExportOptions:
    """How masks become detection labels."""

    val_fraction: float = 0.15  # share of images in val; Table A2: 71 of 471 = 0.151
    seed: int = 42  # shuffling seed of the train/val split (Table A2)
    class_name: str = "hook"  # the single class; Table A2 trained on "hook"
    min_box_area: int = 50  # px; smaller occluder components are noise, not objects
    skip_missing: bool = False  # use only images that have a mask instead of refusing


PRESETS: dict[str, YoloExportOptions] = {"paper": YoloExportOptions()}


def boxes_from_mask(occluder: np.ndarray, min_area: int = 0) -> np.ndarray:
    """[B x 4] int64 (x0, y0, x1, y1) px, exclusive x1/y1, one per 8-connected component.

    ``occluder``: [H x W] bool, True = occluder. Components of fewer than
    ``min_area`` pixels are dropped. Rows are sorted by (y0, x0).
    """
    if occluder.ndim != 2 or occluder.dtype != bool:
        raise ValueError(f"occluder must be [H x W] bool, got {occluder.dtype} {occluder.shape}")
    n, _, stats, _ = cv2.connectedComponentsWithStats(occluder.astype(np.uint8), connectivity=8)
    rows = []
    for label in range(1, n):
        x, y, w, h, area = stats[label]
        if area >= max(min_area, 1):
            rows.append((x, y, x + w, y + h))
    boxes = np.array(rows, np.int64).reshape(-1, 4)
    return boxes[np.lexsort((boxes[:, 0], boxes[:, 1]))] if len(boxes) else boxes


def yolo_label_lines(boxes: np.ndarray, size: tuple[int, int], class_id: int = 0) -> list[str]:
    """YOLO ``class cx cy w h`` lines, normalised by ``size`` = (width, height) px."""
    width, height = size
    lines = []
    for x0, y0, x1, y1 in boxes:
        cx, cy = (x0 + x1) / 2 / width, (y0 + y1) / 2 / height
        w, h = (x1 - x0) / width, (y1 - y0) / height
        lines.append(f"{class_id} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}")
    return lines


def split(names: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Shuffle ``names`` with ``seed`` and cut off ``round(val_fraction * n)`` for val.

    A non-zero fraction always leaves at least one image on each side when n >= 2.
    Both lists come back in the input order.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ColmaskError(f"val fraction must be in [0, 1), got {val_fraction}")
    n = len(names)
    n_val = round(val_fraction * n)
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    order = np.random.default_rng(seed).permutation(n)
    val_set = set(order[:n_val].tolist())
    train = [name for i, name in enumerate(names) if i not in val_set]
    val = [name for i, name in enumerate(names) if i in val_set]
    return train, val


def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _data_yaml(out: Path, class_name: str) -> str:
    # JSON strings are valid YAML scalars, so odd paths and class names stay safe
    return (
        f"path: {json.dumps(str(out))}\n"
        "train: images/train\n"
        "val: images/val\n"
        "names:\n"
        f"  0: {json.dumps(class_name)}\n"
    )


def export(
    masks: str | Path,
    images: str | Path,
    out: str | Path,
    *,
    options: YoloExportOptions | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``out`` as a YOLO detection dataset of ``images`` labelled by ``masks``.

    ``masks`` is a colmask mask folder (COLMAP naming, 0 = invalid). Returns
    the path of ``data.yaml``. Refuses a finished ``out`` unless ``overwrite``.
    """
    options = options or YoloExportOptions()
    masks, images = Path(masks), Path(images)
    sequence = list_images(images, allow_mixed_sizes=True)
    if not masks.is_dir():
        raise ColmaskError(f"mask folder not found: {masks}")
    names = list(sequence.names)
    if options.skip_missing:
        names = [n for n in names if (masks / colmap_mask_name(n)).is_file()]
        if not names:
            raise ColmaskError(f"no image in {images} has a mask in {masks}")
    find_masks(masks, names)  # every missing mask named before anything is written
    border_path = masks / CAMERA_MASK
    out = prepare_output(out, overwrite=overwrite, inputs=[masks, images])

    sizes = dict(zip(sequence.names, sequence.sizes, strict=True))
    border = None
    if border_path.is_file():
        border = ~read_mask(border_path)
    train, val = split(names, options.val_fraction, options.seed)
    subset_of = {name: "train" for name in train} | {name: "val" for name in val}
    n_boxes = {"train": 0, "val": 0}
    n_background = 0
    for name in progress(names, desc="export-yolo"):
        subset = subset_of[name]
        size = sizes[name]
        occluder = ~read_mask(masks / colmap_mask_name(name), size)
        if border is not None and border.shape == occluder.shape:
            occluder &= ~border
        boxes = boxes_from_mask(occluder, options.min_box_area)
        n_boxes[subset] += len(boxes)
        n_background += not len(boxes)
        _copy(images / name, out / "images" / subset / name)
        label = PurePosixPath(name).with_suffix(".txt").as_posix()
        lines = yolo_label_lines(boxes, size)
        write_text(out / "labels" / subset / label, "".join(line + "\n" for line in lines))
    for subset in ("train", "val"):  # Ultralytics wants both folders even when one is empty
        (out / "images" / subset).mkdir(parents=True, exist_ok=True)
        (out / "labels" / subset).mkdir(parents=True, exist_ok=True)
    data_yaml = write_text(out / "data.yaml", _data_yaml(out, options.class_name))
    write_json(
        out / "export_report.json",
        {
            "images": len(names),
            "train": len(train),
            "val": len(val),
            "boxes": n_boxes,
            "background_images": n_background,
            "border_removed": border is not None,
            "options": asdict(options),
            "split": {"train": train, "val": val},
            "masks": str(masks.resolve()),
            "source_images": str(images.resolve()),
        },
    )
    finish_output(out)
    return data_yaml
