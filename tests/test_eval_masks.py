"""Mask metrics: hand-counted cases, the empty-mask definitions, the CLI and its JSON."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.evaluate.masks import METRIC_KEYS, confusion, evaluate, summarize
from colmask.io.mask_files import write_mask


def _occ(shape, *boxes):
    mask = np.zeros(shape, bool)
    for y0, y1, x0, x1 in boxes:
        mask[y0:y1, x0:x1] = True
    return mask


def test_confusion_counts_by_hand():
    gt = _occ((10, 10), (0, 4, 0, 5))  # 20 px
    pred = _occ((10, 10), (2, 6, 0, 5))  # 20 px, 10 overlapping
    c = confusion(pred, gt)
    assert (c.tp, c.fp, c.fn, c.tn) == (10, 10, 10, 70)
    m = c.metrics()
    assert m["IoU"] == pytest.approx(10 / 30)
    assert m["Dice"] == pytest.approx(0.5)
    assert m["precision"] == pytest.approx(0.5) and m["recall"] == pytest.approx(0.5)


def test_empty_cases_are_defined():
    empty, full = np.zeros((4, 4), bool), _occ((4, 4), (0, 2, 0, 2))
    assert confusion(empty, empty).metrics() == {
        "IoU": 1.0, "Dice": 1.0, "precision": 1.0, "recall": 1.0}
    missed = confusion(empty, full).metrics()  # nothing predicted, occluder present
    assert missed == {"IoU": 0.0, "Dice": 0.0, "precision": 1.0, "recall": 0.0}
    false_alarm = confusion(full, empty).metrics()
    assert false_alarm == {"IoU": 0.0, "Dice": 0.0, "precision": 0.0, "recall": 1.0}


def test_micro_pools_counts_and_mean_does_not():
    gt = [_occ((10, 10), (0, 10, 0, 10)), _occ((10, 10), (0, 1, 0, 1))]
    pred = [gt[0].copy(), np.zeros((10, 10), bool)]
    s = summarize([confusion(p, g) for p, g in zip(pred, gt, strict=True)])
    assert s["mIoU"] == pytest.approx(0.5)
    assert s["micro_IoU"] == pytest.approx(100 / 101)
    assert s["pixel_accuracy"] == pytest.approx(199 / 200)
    assert s["n_images"] == 2


def test_ignore_excludes_pixels():
    gt = _occ((10, 10), (0, 5, 0, 10))
    pred = _occ((10, 10), (0, 10, 0, 10))
    ignore = _occ((10, 10), (5, 10, 0, 10))  # the false-positive half
    assert confusion(pred, gt, ignore).metrics()["IoU"] == 1.0
    assert confusion(pred, gt).metrics()["IoU"] == 0.5


def _write_folder(folder, masks):
    for name, occ in masks.items():
        write_mask(folder / name, ~occ)


def test_evaluate_folders_and_cli_json(tmp_path):
    gt = {"a.jpg.png": _occ((8, 8), (0, 4, 0, 4)), "sub/b.jpg.png": _occ((8, 8))}
    pred = {"a.jpg.png": _occ((8, 8), (0, 4, 0, 2)), "sub/b.jpg.png": _occ((8, 8)),
            "extra.jpg.png": _occ((8, 8))}
    _write_folder(tmp_path / "gt", gt)
    _write_folder(tmp_path / "pred", pred)
    write_mask(tmp_path / "gt" / "camera_mask.png", np.ones((8, 8), bool))  # not an image mask
    result = evaluate(tmp_path / "pred", tmp_path / "gt")
    assert result["n_images"] == 2
    assert result["mIoU"] == pytest.approx((0.5 + 1.0) / 2)
    assert result["mRecall"] == pytest.approx(0.75)
    assert result["mPrecision"] == pytest.approx(1.0)

    ignore = tmp_path / "ignore.png"
    write_mask(ignore, ~_occ((8, 8), (0, 8, 2, 8)))  # keep columns 0-1 only
    out = tmp_path / "m.json"
    assert main(["eval", "masks", str(tmp_path / "pred"), str(tmp_path / "gt"),
                 "--ignore", str(ignore), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(METRIC_KEYS) <= set(data)
    assert data["mIoU"] == pytest.approx(1.0)


def test_missing_prediction_is_an_error(tmp_path, capsys):
    _write_folder(tmp_path / "gt", {"a.jpg.png": _occ((4, 4))})
    (tmp_path / "pred").mkdir()
    with pytest.raises(ColmaskError, match="a.jpg.png"):
        evaluate(tmp_path / "pred", tmp_path / "gt")
    assert main(["eval", "masks", str(tmp_path / "pred"), str(tmp_path / "gt")]) == 2
    assert "colmask: error:" in capsys.readouterr().err


def test_size_mismatch_names_the_file(tmp_path):
    _write_folder(tmp_path / "gt", {"a.jpg.png": _occ((4, 4))})
    _write_folder(tmp_path / "pred", {"a.jpg.png": _occ((5, 4))})
    with pytest.raises(ColmaskError, match="a.jpg.png"):
        evaluate(tmp_path / "pred", tmp_path / "gt")


def test_help_smoke():
    out = subprocess.run([sys.executable, "-m", "colmask", "eval", "masks", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "--ignore" in out and "--json" in out
