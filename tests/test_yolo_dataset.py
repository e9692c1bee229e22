"""``colmask export-yolo``: boxes from mask components, the split, the files on disk."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.files import INCOMPLETE
from colmask.io.mask_files import CAMERA_MASK, write_mask
from colmask.io.yolo_dataset import (
    YoloExportOptions,
    boxes_from_mask,
    export,
    split,
    yolo_label_lines,
)

W, H = 96, 64
BORDER = 4  # px of black frame on every side


def _boxes_of(i: int) -> list[tuple[int, int, int, int]]:
    """The occluder rectangles (x0, y0, x1, y1), exclusive, drawn into image ``i``."""
    if i % 3 == 2:
        return []  # a background image
    boxes = [(10 + i, 12, 30 + i, 40)]
    if i % 2:
        boxes.append((60, 8 + i, 80, 20 + i))
    return boxes


@pytest.fixture
def scene(tmp_path):
    """6 images in two subfolders, COLMAP-named masks with a black border and a camera mask."""
    images, masks = tmp_path / "images", tmp_path / "masks"
    border = np.ones((H, W), bool)
    border[BORDER:-BORDER, BORDER:-BORDER] = False
    names = []
    for i in range(6):
        name = f"{'a' if i < 3 else 'b'}/frame{i}.png"
        names.append(name)
        image = np.full((H, W, 3), 120, np.uint8)
        image[border] = 0
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(images / name), image)
        occluder = border.copy()
        for x0, y0, x1, y1 in _boxes_of(i):
            occluder[y0:y1, x0:x1] = True
        occluder[30, 50] = True  # a 1 px speck: below min_box_area
        write_mask(masks / f"{name}.png", ~occluder)
    write_mask(masks / CAMERA_MASK, ~border)
    return images, masks, names


def _read_labels(path) -> list[tuple[int, int, int, int]]:
    """Label lines back to exclusive pixel boxes."""
    boxes = []
    for line in path.read_text().splitlines():
        cls, cx, cy, w, h = line.split()
        assert cls == "0"
        cx, cy, w, h = float(cx) * W, float(cy) * H, float(w) * W, float(h) * H
        boxes.append(tuple(round(v) for v in (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)))
    return sorted(boxes)


def test_boxes_from_mask_one_per_component_and_min_area():
    mask = np.zeros((50, 60), bool)
    mask[5:10, 20:40] = True
    mask[30:45, 2:8] = True
    mask[0, 59] = True
    boxes = boxes_from_mask(mask, min_area=2)
    assert boxes.tolist() == [[20, 5, 40, 10], [2, 30, 8, 45]]
    assert len(boxes_from_mask(mask)) == 3
    assert boxes_from_mask(np.zeros((4, 4), bool)).shape == (0, 4)
    with pytest.raises(ValueError, match="bool"):
        boxes_from_mask(mask.astype(np.uint8))


def test_label_lines_are_normalised_centre_size():
    (line,) = yolo_label_lines(np.array([[20, 5, 40, 10]]), (100, 50))
    assert line == "0 0.300000 0.150000 0.200000 0.100000"


def test_split_is_seeded_disjoint_and_keeps_both_sides():
    names = [f"f{i}" for i in range(471)]
    train, val = split(names, 0.15, 42)
    assert (len(train), len(val)) == (400, 71)  # the paper's 400/71
    assert sorted(train + val) == sorted(names) and not set(train) & set(val)
    assert split(names, 0.15, 42) == (train, val)
    assert split(names, 0.15, 7)[1] != val
    assert [len(s) for s in split(["a", "b"], 0.01, 0)] == [1, 1]
    assert split(["a", "b", "c"], 0.0, 0) == (["a", "b", "c"], [])
    with pytest.raises(ColmaskError, match="val fraction"):
        split(names, 1.0, 0)


def test_export_writes_boxes_without_border_and_a_data_yaml(scene, tmp_path):
    images, masks, names = scene
    out = tmp_path / "dataset"
    data_yaml = export(masks, images, out, options=YoloExportOptions(val_fraction=0.34, seed=3))
    assert data_yaml == out / "data.yaml"
    report = json.loads((out / "export_report.json").read_text())
    train, val = report["split"]["train"], report["split"]["val"]
    assert len(val) == 2 and sorted(train + val) == sorted(names)
    for i, name in enumerate(names):
        subset = "val" if name in val else "train"
        assert (out / "images" / subset / name).read_bytes() == (images / name).read_bytes()
        label = out / "labels" / subset / name.replace(".png", ".txt")
        assert _read_labels(label) == sorted(_boxes_of(i)), name
    assert report["background_images"] == 2
    assert sum(report["boxes"].values()) == sum(len(_boxes_of(i)) for i in range(6))
    text = data_yaml.read_text()
    assert f'path: "{out.resolve()}"' in text
    assert "train: images/train" in text and "val: images/val" in text
    assert '0: "hook"' in text
    assert not (out / INCOMPLETE).exists()


def test_export_without_camera_mask_boxes_the_border_too(scene, tmp_path):
    images, masks, _ = scene
    (masks / CAMERA_MASK).unlink()
    out = tmp_path / "dataset"
    export(masks, images, out, options=YoloExportOptions(val_fraction=0.0))
    # the frame is one component touching every edge: its box is the whole image
    assert (0, 0, W, H) in _read_labels(out / "labels" / "train" / "a" / "frame2.txt")


def test_export_refuses_existing_output_and_missing_masks(scene, tmp_path):
    images, masks, names = scene
    out = tmp_path / "dataset"
    export(masks, images, out)
    with pytest.raises(ColmaskError, match="already exists"):
        export(masks, images, out)
    export(masks, images, out, options=YoloExportOptions(seed=1), overwrite=True)
    assert json.loads((out / "export_report.json").read_text())["options"]["seed"] == 1

    (masks / f"{names[4]}.png").unlink()
    with pytest.raises(ColmaskError, match="frame4"):
        export(masks, images, tmp_path / "other")
    assert not (tmp_path / "other").exists()  # refused before writing anything
    export(masks, images, tmp_path / "other", options=YoloExportOptions(skip_missing=True))
    assert json.loads((tmp_path / "other" / "export_report.json").read_text())["images"] == 5
    with pytest.raises(ColmaskError, match="overlaps"):
        export(masks, images, images / "dataset", options=YoloExportOptions(skip_missing=True))


def test_cli_export_yolo(scene, tmp_path, capsys):
    images, masks, _ = scene
    out = tmp_path / "dataset"
    argv = ["export-yolo", str(masks), str(images), "-o", str(out), "--seed", "5",
            "--class-name", "crane hook", "--val-fraction", "0.5"]
    assert main(argv) == 0
    assert capsys.readouterr().out.strip() == str(out / "data.yaml")
    report = json.loads((out / "export_report.json").read_text())
    assert (report["train"], report["val"], report["options"]["seed"]) == (3, 3, 5)
    assert '0: "crane hook"' in (out / "data.yaml").read_text()
    assert main(argv) == 2
    assert "already exists" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0


def test_export_yolo_help_runs():
    result = subprocess.run(
        [sys.executable, "-m", "colmask", "export-yolo", "--help"],
        capture_output=True, text=True, check=True,
    )
    assert "--val-fraction" in result.stdout
