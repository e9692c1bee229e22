"""The dense stage's masks: occluders grown by the margin, the frame border left as it is."""

from __future__ import annotations

import numpy as np
import pytest
import toy_dense_scene as toy

from colmask.cli import main
from colmask.dense.validity import MASK_MARGIN, DenseMasks, grow_occluders, margin_px
from colmask.dense.workspace import read_workspace
from colmask.errors import ColmaskError

W, H = 64, 48


def _frame(px: int) -> np.ndarray:
    border = np.zeros((H, W), bool)
    border[:px] = border[-px:] = border[:, :px] = border[:, -px:] = True
    return border


def test_occluders_grow_by_the_margin_and_the_border_does_not():
    border = _frame(3)
    occluder = np.zeros((H, W), bool)
    occluder[20:24, 30:34] = True
    valid = ~(border | occluder)
    grown = grow_occluders(valid, border, 2)
    assert not grown[20:24, 28:36].any() and not grown[18:26, 30:34].any()
    assert grown[20, 27] and grown[17, 31] and grown[20, 36]  # 3 px away: still valid
    assert grown[3, 3:-3].all() and grown[3:-3, 3].all()  # the band beside the border stays
    assert (grown[border] == valid[border]).all()
    assert (grow_occluders(valid, border, 0) == valid).all()


def test_an_occluder_on_the_border_grows_inwards_only():
    border = _frame(2)
    cable = np.zeros((H, W), bool)
    cable[:20, 10:12] = True  # hangs from the top edge, through the border
    grown = grow_occluders(~(border | cable), border, 3)
    assert not grown[2:20, 7:15].any() and not grown[20:23, 10:12].any()  # sides and end
    assert grown[2:30, 20:40].all() and grown[23, 10]


def test_the_margin_scales_with_the_longest_side():
    assert margin_px(3, (640, 360)) == 3 and margin_px(3, (360, 640)) == 3
    assert margin_px(3, (1882, 1056)) == 9 and margin_px(3, (64, 48)) == 0
    assert margin_px(0, (4000, 3000)) == 0


def _workspace(tmp_path, masks: list[np.ndarray]):
    toy.build(tmp_path, size=(W, H), n_views=len(masks))
    folder = tmp_path / "grown_masks"
    folder.mkdir()
    ws = read_workspace(tmp_path)
    for view, valid in zip(ws.views, masks, strict=True):
        toy.cv2.imwrite(str(folder / f"{view.name}.png"), np.where(valid, 255, 0).astype(np.uint8))
    return ws, folder


def test_the_border_is_what_every_mask_marks_at_the_image_edge(tmp_path):
    """A black frame is in every mask; a cable from the top edge that moves between frames and
    a blob that sits still inside the image are occluders: both grow."""
    border = _frame(3)
    masks = []
    for k in range(3):
        occluder = np.zeros((H, W), bool)
        occluder[:20, 10 + 8 * k : 12 + 8 * k] = True  # the moving cable
        occluder[30:34, 40:44] = True  # the same blob in every frame, off the edge
        masks.append(~(border | occluder))
    ws, folder = _workspace(tmp_path, masks)
    dense = DenseMasks(ws, folder, margin=20)  # 2 px at 64 px wide
    for view, valid in zip(ws.views, masks, strict=True):
        expected = grow_occluders(valid, border, 2)
        got = dense.valid(view)
        assert (got == expected).all()
        assert got.sum() < valid.sum() and got[3, 30] and got[40, 3]
    assert dense.report() == {
        "masks": str(folder), "mask_margin": 20, "mask_margin_px": {f"{W}x{H}": 2}
    }
    plain = DenseMasks(ws, folder, margin=0)
    assert (plain.valid(ws.views[0]) == masks[0]).all()
    near = plain.near_occluder(ws.views[0], 20)  # 2 px: beside the cable and the blob only
    assert near[5, 12] and near[5, 13] and not near[5, 14] and not near[5, 10]
    assert near[31, 38] and not near[31, 37] and not near[3, 30] and not (near & ~masks[0]).any()


def test_bad_margins_and_sizes_are_refused_before_any_work(tmp_path, capsys):
    ws, folder = _workspace(tmp_path, [np.ones((H, W), bool)] * 2)
    with pytest.raises(ColmaskError, match="--mask-margin"):
        DenseMasks(ws, folder, margin=-1)
    toy.cv2.imwrite(str(folder / f"{ws.views[1].name}.png"), np.full((H - 8, W), 255, np.uint8))
    with pytest.raises(ColmaskError, match="undistorted"):
        DenseMasks(ws, folder, margin=MASK_MARGIN)
    assert main(["fuse", str(tmp_path), "-o", str(tmp_path / "c.ply"), "--masks", str(folder),
                 "--mask-margin", "-1"]) == 2
    assert "--mask-margin" in capsys.readouterr().err
