"""Border mask, degenerate screening and clean-up (paper section 3.2.3, Tables A1-A2)."""

from __future__ import annotations

import numpy as np
import pytest

from colmask.masks import postprocess as pp


def _frames(n=4, h=60, w=80, frame=0, seed=0):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        img = rng.integers(40, 255, (h, w, 3), dtype=np.uint8)
        if frame:
            img[:frame] = img[-frame:] = 3
            img[:, :frame] = img[:, -frame:] = 3
        img[25:30, 35:40] = 0  # a dark object inside the frame, dark in every frame
        frames.append(img)
    return frames


def test_border_mask_with_black_frame():
    border = pp.common_border_mask(_frames(frame=4))
    assert border[:4].all() and border[:, -4:].all()
    assert not border[4:-4, 4:-4].any()  # the dark interior object is not border
    assert border.sum() == 60 * 80 - 52 * 72


def test_border_mask_without_frame_is_empty():
    assert not pp.common_border_mask(_frames(frame=0)).any()


def test_border_is_an_intersection_over_the_sequence():
    frames = _frames(frame=2)
    frames[1][:, :10] = 0  # one frame darker on the left: not a border for the sequence
    border = pp.common_border_mask(frames)
    assert not border[10:-10, 2:10].any() and border[:, :2].all()


def test_border_grows_over_pixels_dark_in_most_frames():
    frames = _frames(n=5, frame=3)
    for k, image in enumerate(frames):  # JPEG ringing: a row next to the frame, bright
        image[3, 3:-3] = 40 if k in (1, 3) else 8  # in 2 of 5 frames
    frames[0][:, 3:5] = 3  # dark in 1 of 5 frames only: stays out
    for k in range(3):  # dark in 3 of 5 frames, but away from the frame: stays out
        frames[k][20:24, 20:24] = 0
    border = pp.common_border_mask(frames)
    assert border[3, 3:-3].all()
    assert not border[10:-10, 3:5].any() and not border[20:24, 20:24].any()
    assert border.sum() == 60 * 80 - 54 * 74 + 74


def test_border_majority_needs_a_pixel_dark_in_every_frame():
    frames = _frames(n=3)
    for k in range(2):  # a dark patch on the edge in 2 of 3 frames: scene, not border
        frames[k][0:6, 0:6] = 0
    assert not pp.common_border_mask(frames).any()


def test_border_threshold_is_max_rgb_at_most_10():
    img = np.full((10, 10, 3), 100, np.uint8)
    img[0] = (10, 10, 10)
    img[-1] = (11, 0, 0)
    border = pp.common_border_mask([img])
    assert border[0].all() and not border[-1].any()


def _blank(h=100, w=160):
    return np.zeros((h, w), bool)


def test_screening_accepts_a_central_hook_and_a_cable_crossing_the_edge():
    hook = _blank()
    hook[40:60, 70:90] = True
    assert pp.screen(hook).accepted
    cable = _blank()
    cable[0:70, 78:82] = True  # hangs from the top edge down to the hook
    cable[60:75, 70:90] = True
    verdict = pp.screen(cable)
    assert verdict.accepted, verdict


def test_screening_rejects_empty_oversized_and_edge_dominated():
    assert pp.screen(_blank()).reason == "empty"
    big = _blank()
    big[:, :120] = True
    assert pp.screen(big).reason == "too_large"
    strip = _blank()
    strip[:, :3] = True
    strip[:3, :] = True  # a response hugging two frame edges
    assert pp.screen(strip).reason == "edge_dominated"
    corner = _blank()
    corner[:45, :75] = True  # the "top-left" response, under the size limit
    assert pp.screen(corner).reason == "edge_dominated"


def test_screening_measures_inside_the_border():
    border = _blank()
    border[:5] = border[-5:] = True
    border[:, :5] = border[:, -5:] = True
    strip = _blank()
    strip[5:8, 5:-5] = True  # hugs the inner edge of the black frame
    assert pp.screen(strip, border).reason == "edge_dominated"
    only_border = border.copy()
    assert pp.screen(only_border, border).reason == "empty"


def test_screening_can_be_disabled():
    big = _blank()
    big[:, :150] = True
    assert pp.screen(big, options=pp.PostprocessOptions(screen=False)).accepted


def test_clean_steps():
    mask = _blank()
    mask[20:60, 20:60] = True
    mask[35:40, 35:40] = False  # a 25 px hole
    mask[80:82, 100:102] = True  # a 4 px speck
    opts = pp.PostprocessOptions(min_component_area=10, max_hole_area=30)
    out = pp.clean(mask, opts)
    assert out[35:40, 35:40].all() and not out[80:82, 100:102].any()
    kept_hole = pp.clean(mask, pp.PostprocessOptions(max_hole_area=20))
    assert not kept_hole[35:40, 35:40].any()
    opened = pp.clean(mask, pp.PostprocessOptions(opening=5))
    assert not opened[80:82, 100:102].any() and opened[30, 30]
    closed = pp.clean(mask, pp.PostprocessOptions(closing=7))
    assert closed[37, 37]


def test_holes_touching_the_image_edge_are_not_filled():
    mask = _blank()
    mask[:, 10:30] = True
    mask[0:5, 15:20] = False  # a notch open to the top edge
    assert not pp.fill_holes(mask, 1000)[0:5, 15:20].any()


def test_validity_map_merges_occluder_and_border():
    border = _blank()
    border[:2] = True
    occ = _blank()
    occ[50, 50] = True
    valid = pp.validity_map(occ, border)
    assert not valid[:2].any() and not valid[50, 50] and valid[60, 60]
    assert pp.validity_map(None, border).sum() == border.size - border.sum()
    with pytest.raises(ValueError):
        pp.validity_map(occ[:10], border)


def test_presets_hold_table_a2_values():
    assert (
        pp.PRESETS["text-prompt"].closing == 3 and pp.PRESETS["text-prompt"].max_hole_area == 1000
    )
    assert pp.PRESETS["manual-sam2"].min_component_area == 500
    assert pp.PRESETS["paper"] == pp.PostprocessOptions()
