"""The weight-free ``geometry`` segmenter on scenes with a known occluder, and its bad input."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from fakes.translating import translating_frames

from colmask import plugins
from colmask.errors import ColmaskError
from colmask.evaluate.masks import confusion, evaluate
from colmask.images import list_images
from colmask.masks.generate import generate
from colmask.masks.segmenters.geometry.parallax import Step, reversals
from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter, GeometryWarning

H, W = 240, 320
PATCH = (90, 150, 130, 200)  # y0, y1, x0, x1


def texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        img += cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.dstack([img, 255 - img, np.roll(img, 17, axis=1)]).astype(np.uint8)


def write_sequence(folder, n: int, occluder_dy: float = 0.0, parallax: float = 1.5,
                   occluder_dx: float = 0.0, sway: float = 0.0):
    """A camera translating along x over a curved textured surface, and a textured
    occluder patch that stays still (``occluder_dy`` = 0) or moves down; masks [H x W].

    ``parallax`` px/frame: the stillness test assumes the scene moves like its
    homography within a few px; the flow test needs parallax for a well-posed F.
    """
    base, occ = texture(H, W + 600, 1), texture(80, 90, 3)[..., ::-1]
    frames, masks = translating_frames(base, occ, (H, W), PATCH, n, occluder_dy, parallax,
                                       occluder_dx, sway)
    folder.mkdir(parents=True, exist_ok=True)
    for t, img in enumerate(frames):
        cv2.imwrite(str(folder / f"f{t:02d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return list_images(folder), masks


def iou(result, mask) -> float:
    return confusion(result.occluder, mask).metrics()["IoU"]


def test_registered_as_the_default_name():
    assert plugins.get("segmenter", "geometry") is GeometrySegmenter


def test_still_occluder_found_by_the_second_cue_or_off_the_scene_motion(tmp_path):
    sequence, masks = write_sequence(tmp_path / "images", 8)
    results = list(GeometrySegmenter().segment(sequence))
    assert [r.index for r in results] == list(range(8))
    assert all(r.occluder.shape == (H, W) and r.occluder.dtype == bool for r in results)
    assert np.mean([iou(r, masks[r.index]) for r in results]) > 0.7
    flow_only = GeometrySegmenter(stationary_cue=False)
    epipolar = GeometrySegmenter(stationary_cue=False)
    epipolar.config = dataclasses.replace(epipolar.config, flow_scene_px=0.0)
    # the pure-translation blind spot of the epipolar test: still patch and scene agree
    # with one F; the flow's distance from the scene's motion has no such blind spot
    assert np.mean([iou(r, masks[r.index]) for r in epipolar.segment(sequence)]) < 0.2
    assert np.mean([iou(r, masks[r.index]) for r in flow_only.segment(sequence)]) > 0.5


def test_moving_occluder_found_by_the_flow_cue(tmp_path):
    sequence, masks = write_sequence(tmp_path / "images", 5, occluder_dy=8.0, parallax=6.0)
    results = list(GeometrySegmenter(stationary_cue=False).segment(sequence))
    assert np.mean([iou(r, masks[r.index]) for r in results[1:-1]]) > 0.5


def test_an_object_moving_along_the_epipolar_lines_is_found_off_the_scene_motion(tmp_path):
    # the camera translates along x, the object moves along x too (3 px/frame against the
    # scene's 10): its flow fits F, so only its distance from the scene's motion finds it
    # (and its matches that leave the scene's motion give the region its votes)
    sequence, masks = write_sequence(tmp_path / "images", 10, occluder_dx=3.0)
    on = GeometrySegmenter()
    on.config = dataclasses.replace(on.config, flow_scene_px=2.0)
    off = GeometrySegmenter()
    off.config = dataclasses.replace(off.config, flow_scene_px=0.0)
    core = slice(2, -2)  # both sides of the sequence in the comparisons
    found = list(on.segment(sequence))[core]
    assert np.mean([iou(r, masks[r.index]) for r in found]) > 0.7
    assert np.mean([iou(r, masks[r.index]) for r in list(off.segment(sequence))[core]]) < 0.3
    for r in found:  # where the object was and will be (beyond a 3 px band): background now
        near = cv2.dilate(masks[r.index].astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        trail = (masks[max(r.index - 4, 0)] | masks[min(r.index + 4, 9)]) & ~near
        assert r.occluder[trail].mean() < 0.1


def test_scene_score_marks_moved_ground_even_beside_a_still_occluder():
    """The converse of the stillness test: textured ground that moved with the scene scores,
    within the 4 px sway tolerance of a still patch too; the patch itself never does."""
    from colmask.masks.segmenters.geometry.cues import stillness_map

    ground, patch = texture(H, W + 40, 1), texture(60, 70, 3)[..., ::-1]
    y0, y1, x0, x1 = PATCH[0], PATCH[0] + 60, PATCH[2], PATCH[2] + 70
    this, other = ground[:, :W].copy(), ground[:, 12:W + 12].copy()  # scene shifts 12 px left
    this[y0:y1, x0:x1] = other[y0:y1, x0:x1] = patch
    shift = np.array([[1.0, 0, -12], [0, 1, 0], [0, 0, 1]])
    still, inside, scene = stillness_map(this, other, shift, 3, 25.0, 4)
    occluder = np.zeros((H, W), bool)
    occluder[y0:y1, x0:x1] = True
    ring = cv2.dilate(occluder.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    ring &= ~occluder & inside
    interior = cv2.erode(occluder.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = inside & ~occluder & ~(cv2.dilate(ring.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    assert still[occluder].mean() > 0.2 and still[far].mean() < 0.02
    assert scene[interior].max() == 0
    assert scene[ring].mean() > 0.3  # the 4 px envelope alone would call the ring still
    assert scene[far].mean() > 0.5


def test_rig_motion_follows_a_swinging_patch_not_the_ground_behind_it():
    """The rig's own motion is measured on the still region's pixels only: a patch that
    swung 7 px right while the ground moved 12 px left is found to have moved 7 px (at
    half size: within 2 px), and nothing is defined far from it. Told the scene's motion,
    a region that moved with the scene is left out."""
    from colmask.masks.segmenters.geometry.sway import rig_motion

    ground, patch = texture(H, W + 40, 1), texture(60, 70, 3)[..., ::-1]
    y0, y1, x0, x1 = PATCH[0], PATCH[0] + 60, PATCH[2], PATCH[2] + 70
    this, other = ground[:, :W].copy(), ground[:, 12:W + 12].copy()
    this[y0:y1, x0:x1] = patch
    other[y0:y1, x0 + 7:x1 + 7] = patch
    region = np.zeros((H, W), bool)
    region[y0:y1, x0:x1] = True
    shift, defined = rig_motion(this, other, region, 10, 3)
    interior = np.zeros((H, W), bool)
    interior[y0 + 16:y1 - 16, x0 + 16:x1 - 16] = True
    assert defined[interior].all()
    assert np.abs(shift[interior, 0] - 7).max() <= 2 and np.abs(shift[interior, 1]).max() <= 2
    near = cv2.dilate(region.astype(np.uint8), np.ones((65, 65), np.uint8)) > 0
    assert not defined[~near].any()
    assert rig_motion(this, this, region, 10, 3) is None  # did not move: nothing to add
    # ground that moved 6 px with the scene is the scene's, not a rig's, once told the scene
    moved = ground[:, 6:W + 6]
    scene = np.array([[1.0, 0, -6], [0, 1, 0], [0, 0, 1]])
    assert rig_motion(ground[:, :W], moved, region, 10, 3) is not None
    assert rig_motion(ground[:, :W], moved, region, 10, 3, scene) is None


def test_a_swinging_bar_stays_still_to_the_rig_motion_hypothesis(tmp_path):
    """A 14 px bar that swings +-7 px across itself while the camera passes (a cable below
    a trolley camera) is not still within the 3 px tolerance in most comparisons: the
    stillness cue alone (flow cue off) finds it better when the rig's own motion is
    searched."""
    bar = (116, 130, 60, 260)  # y0, y1, x0, x1: across the camera's motion, swinging in y
    frames, masks = translating_frames(texture(H, W + 600, 1), texture(20, 220, 3), (H, W),
                                       bar, 10, 0.0, 1.5, sway=7.0)
    folder = tmp_path / "images"
    folder.mkdir()
    for t, img in enumerate(frames):
        cv2.imwrite(str(folder / f"f{t:02d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    sequence, found = list_images(folder), {}
    for radius in (0, 10):
        seg = plugins.create("segmenter", "geometry", still_sway=str(radius))  # as --option
        seg.config = dataclasses.replace(seg.config, flow_cue=False)
        results = list(seg.segment(sequence))[2:-2]
        found[radius] = np.mean([iou(r, masks[r.index]) for r in results])
        swung = seg.report()["still_comparisons"].get("swung", 0)
        assert (swung > 0) == (radius > 0), swung
    assert found[10] > 0.7 and found[10] > found[0] + 0.05, found
    assert GeometrySegmenter().config.still_sway == 0  # off unless asked for (docs/masks.md)
    assert GeometrySegmenter(preset="rig").config.still_sway == 10  # a crane's trolley camera
    assert GeometrySegmenter(preset="rig", still_sway=0).config.still_sway == 0
    with pytest.raises(ColmaskError, match="still_sway must be 0"):
        GeometrySegmenter(still_sway=-1)


def test_scene_fit_map_fits_moved_and_flat_ground_not_a_still_patch():
    """Where the dominant motion explains the colours, a flow anomaly proves nothing: on
    textured ground that moved with the scene and on flat ground (the flow of a thin
    occluder smears over it); a textured patch that stayed still does not fit."""
    from colmask.masks.segmenters.geometry.cues import scene_fit_map

    ground, patch = texture(H, W + 40, 1), texture(60, 70, 3)[..., ::-1]
    y0, y1, x0, x1 = PATCH[0], PATCH[0] + 60, PATCH[2], PATCH[2] + 70
    this, other = ground[:, :W].copy(), ground[:, 12:W + 12].copy()  # scene shifts 12 px left
    this[y0:y1, x0:x1] = other[y0:y1, x0:x1] = patch
    this[20:60, 20:300] = 128  # a flat band of ground, moved with the scene
    other[20:60, 8:288] = 128
    shift = np.array([[1.0, 0, -12], [0, 1, 0], [0, 0, 1]])
    fits = scene_fit_map(this, other, shift, 3, 1, 10.0)
    assert fits[25:55, 30:280].all()
    assert fits[100:220, 230:300].mean() > 0.95
    assert fits[y0 + 3:y1 - 3, x0 + 3:x1 - 3].mean() < 0.1  # by chance, in its flat parts


def test_a_wrong_homography_does_not_make_the_scene_still(tmp_path, monkeypatch):
    """A step H that does not describe the scene's motion (as across a fast slew, where
    few matches survive) explains the colours worse than no motion: comparisons through
    it are dropped and counted, instead of marking the scene still."""
    sequence, masks = write_sequence(tmp_path / "images", 8)
    seg = GeometrySegmenter()
    record = seg._record

    def wrong_step(prompts):
        record(prompts)
        wrong = np.array([[1.0, 0, 25.0], [0, 1, 0], [0, 0, 1]])
        if prompts.index == 4:  # the scene moves 10 px left per frame; claim 25 px right
            seg._steps[(4, 5)] = Step(wrong)
        if prompts.index == 5:
            seg._steps[(5, 4)] = Step(np.linalg.inv(wrong))

    monkeypatch.setattr(seg, "_record", wrong_step)
    results = list(seg.segment(sequence))
    assert seg.report()["still_comparisons"]["rejected"] > 0
    assert np.mean([iou(r, masks[r.index]) for r in results]) > 0.7
    assert max(r.occluder.mean() for r in results) < 3 * masks[0].mean()


def test_object_completion_fills_a_flat_flank_but_not_a_cable():
    """A white blob with a few dark spots on textured green ground, its mask the spots and
    a rim (where the cues have texture): GrabCut in the band completes the flank; a thin
    bar's mask (a cable) is left as it is; invalid pixels stay out."""
    from colmask.masks.segmenters.geometry.regions import complete_objects

    rng = np.random.default_rng(0)
    image = np.clip(rng.normal((60, 140, 60), 15, (160, 240, 3)), 0, 255).astype(np.uint8)
    truth = np.zeros((160, 240), bool)
    cv2.ellipse(truth.view(np.uint8), (90, 80), (45, 30), 0, 0, 360, 1, -1)
    image[truth] = (235, 235, 230)
    spots = np.zeros_like(truth)
    for centre in ((70, 70), (100, 90), (115, 72)):
        cv2.circle(spots.view(np.uint8), centre, 6, 1, -1)
    image[spots] = (120, 70, 40)
    rim = truth & ~(cv2.erode(truth.view(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    partial = (spots | rim) & truth
    cable = np.zeros_like(truth)
    cable[10:150, 200:203] = True
    image[cable] = (30, 30, 30)
    free = np.ones_like(truth)
    done = complete_objects(partial | cable, image, free, 0.005, 0.1, 12)
    assert iou_masks(partial, truth) < 0.6 and iou_masks(done & ~cable, truth) > 0.9
    assert np.array_equal(done[:, 190:], cable[:, 190:])  # thin: not an object to complete
    free[:, :90] = False  # the left half moved with the scene
    assert not complete_objects(partial, image, free, 0.005, 0.1, 12)[:, :90].any()


def test_colour_snap_moves_an_offset_boundary_onto_the_occluder():
    """A cable-like dark bar over light, noisy ground, its mask 2 px too far right: the band
    is re-decided by the local class colours; where the classes look alike, labels stay."""
    from colmask.masks.segmenters.geometry.regions import snap_to_colour

    rng = np.random.default_rng(0)
    image = np.clip(rng.normal(170, 12, (120, 160, 3)), 0, 255).astype(np.uint8)
    truth = np.zeros((120, 160), bool)
    truth[:, 70:78] = True
    image[truth] = (40, 45, 50)
    offset = np.roll(truth, 2, axis=1)
    valid = np.ones_like(truth)
    snapped = snap_to_colour(snap_to_colour(offset, image, valid, 2, 31), image, valid, 2, 31)
    assert iou_masks(offset, truth) < 0.7 and iou_masks(snapped, truth) > 0.95
    assert not snapped[~valid].any()
    # the same bar in the ground's own colour: no evidence, the mask is kept as it was
    flat = np.full_like(image, 170)
    assert np.array_equal(snap_to_colour(offset, flat, valid, 2, 31), offset)
    # invalid pixels (frame border, vetoed scene) never become occluder
    valid[:, :75] = False
    assert not snap_to_colour(offset, image, valid, 2, 31)[:, :75].any()


def iou_masks(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_one_image_gets_an_empty_mask_and_a_warning(tmp_path):
    sequence, _ = write_sequence(tmp_path / "images", 1)
    seg = GeometrySegmenter()
    (result,) = seg.segment(sequence)
    assert not result.occluder.any() and result.occluder.shape == (H, W)
    assert "no_pairs" in result.info["warnings"]
    assert seg.report()["warnings"]["no_mask_found"] == 1


def test_featureless_frames_still_get_masks(tmp_path):
    folder = tmp_path / "flat"
    folder.mkdir()
    for t in range(3):
        cv2.imwrite(str(folder / f"f{t}.png"), np.full((H, W, 3), 100 + t, np.uint8))
    seg = GeometrySegmenter()
    results = list(seg.segment(list_images(folder)))
    assert [r.index for r in results] == [0, 1, 2]
    assert not any(r.occluder.any() for r in results)
    assert seg.report()["warnings"]["few_matches"] >= 2


def test_unknown_preset_names_the_valid_ones():
    with pytest.raises(ColmaskError, match="paper"):
        GeometrySegmenter(preset="nope")


@pytest.mark.slow
def test_crane_small_through_the_masks_stage(crane_small, tmp_path):
    from colmask.masks.generate import generate

    out = generate(crane_small / "images", tmp_path / "masks", segmenter="geometry")
    metrics = evaluate(out, crane_small / "gt" / "masks")
    assert metrics["n_images"] == len(list((crane_small / "images").iterdir()))
    assert metrics["mIoU"] > 0.5 and metrics["mRecall"] > 0.7


def write_two_depths(folder, n: int, far: float = 2.5, near: float = 10.0):
    """A camera translating along x over near ground (``near`` px/frame) with a far band
    above it (``far`` px/frame: trees behind a facade); no occluder at all."""
    h, w = H, W
    base = texture(h, w + 40 * n, 5)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    disparity = np.where(ys < h // 3, far, near + 1.5 * np.sin(xs / 37.0)).astype(np.float32)
    folder.mkdir(parents=True, exist_ok=True)
    for t in range(n):
        img = cv2.remap(base, xs + t * disparity, ys, cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"f{t:02d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return list_images(folder)


def test_plane_and_parallax_explain_a_far_layer_that_one_homography_does_not(tmp_path):
    """A band that moves a quarter as fast as the ground (trees behind a facade): under
    one homography it is unexplained, which is what made parallax look like an occluder
    and makes an image abstain; the residual field, fitted to the band's own matches,
    explains it (``scene_explained``: share of textured pixels the scene's motion fits)."""
    sequence = write_two_depths(tmp_path / "images", 7)
    plain = GeometrySegmenter()
    plain.config = dataclasses.replace(plain.config, parallax_sigma=0.0)
    explained_plain = [r.info["scene_explained"] for r in plain.segment(sequence)]
    results = list(GeometrySegmenter().segment(sequence))
    assert max(explained_plain) < 0.75
    assert min(r.info["scene_explained"] for r in results) > 0.8
    assert max(r.occluder.mean() for r in results) < 0.01  # and no occluder is invented


def test_residual_field_follows_its_matches_and_fades_to_h_without_them():
    from colmask.masks.segmenters.geometry.parallax import Step, identity, residual_field

    rng = np.random.default_rng(0)
    this = rng.uniform([0, 0], [160, 120], (300, 2)).astype(np.float32)  # left half only
    other = this + np.float32([6.0, 0.0])
    H = np.eye(3)
    field = residual_field(this, other, H, (320, 120), sigma=16.0)
    moved = Step(H, field).apply(identity((320, 120)))
    shift = moved[..., 0] - identity((320, 120))[..., 0]
    assert np.abs(shift[20:100, 20:140] - 6.0).max() < 0.6  # among the matches
    assert np.abs(shift[:, 260:]).max() < 0.1  # far from any match: H alone
    assert residual_field(this[:0], other[:0], H, (320, 120), sigma=16.0) is None


def test_flat_areas_have_no_texture_for_the_flow():
    from colmask.masks.segmenters.geometry.cues import texture as texture_map

    gray = cv2.cvtColor(texture(H, W, 2), cv2.COLOR_RGB2GRAY)
    sky = np.linspace(180, 200, W, dtype=np.float32)[None].repeat(H, 0).astype(np.uint8)
    assert texture_map(gray).min() > 1.0 > texture_map(sky).max()


def test_a_fit_that_opencv_refuses_is_a_failed_fit_not_an_exception():
    """OpenCV 5's MAGSAC raises (``!model.empty()``) on some real match sets instead of
    returning no matrix: these are 1117 SIFT matches of DAVIS goat frames 31-32, kept as
    they were. The pair then fails like any other (``geometry_failed``), never the run."""
    from pathlib import Path

    from colmask.interfaces import MatchResult
    from colmask.masks.segmenters.geometry.prompts import PromptOptions, analyse_pair

    data = np.load(Path(__file__).parent / "data" / "magsac_raises.npz")
    p0, p1 = data["p0"], data["p1"]
    with pytest.raises(cv2.error):  # the input still trips OpenCV itself
        cv2.findFundamentalMat(p0, p1, cv2.USAC_MAGSAC, float(data["thr"]), 0.999, 2000)
    index = np.arange(len(p0))
    result = MatchResult(p0, p1, np.column_stack([index, index]), np.ones(len(p0), np.float32))
    options = PromptOptions(reference_width=0, ransac_threshold=float(data["thr"]))
    analysis = analyse_pair((31, 32), result, options)
    assert analysis.stats["status"] == "geometry_failed" and analysis.F is None


def test_a_photo_set_without_occluders_gets_almost_no_mask(shared_data, tmp_path):
    """Real photos of a building (wide baseline, sky, parallax): the motion model does not
    fit them, so the segmenter abstains, says so once, and masks (nearly) nothing."""
    images = tmp_path / "images"
    images.mkdir()
    for path in sorted((shared_data / "sceaux" / "images").glob("*.JPG"))[3:7]:
        # a third of the size, for speed
        small = cv2.resize(cv2.imread(str(path)), (944, 709), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(images / path.name), small)
    with pytest.warns(GeometryWarning, match="abstained"):
        out = generate(images, tmp_path / "masks")
    report = json.loads((out / "masks_report.json").read_text())
    prompts = json.loads((out / "prompts.json").read_text())["images"]
    assert report["mean_foreground_ratio"] < 0.02
    assert len(report["abstained"]) >= 2 and report["warnings"]["abstained"] == len(
        report["abstained"])
    reasons = {p["image"]: p.get("abstained", "") for p in prompts}
    assert all(reasons[name].startswith("motion_model_unfit") for name in report["abstained"])


def _warnings_of(sequence) -> list[str]:
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        results = list(GeometrySegmenter().segment(sequence))
    assert len(results) == len(sequence)
    return [str(w.message) for w in caught if issubclass(w.category, GeometryWarning)]


def test_bad_sequences_each_get_one_line_saying_so(tmp_path):
    """Too short, a parked camera, featureless frames, shuffled frames: a one-line warning
    each; a good sequence gets none."""
    good, _ = write_sequence(tmp_path / "good", 8)
    assert _warnings_of(good) == []
    short, _ = write_sequence(tmp_path / "short", 3)
    assert any("only 3 images" in w for w in _warnings_of(short))
    parked = tmp_path / "parked"
    parked.mkdir()
    frame = cv2.imread(str(sorted((tmp_path / "good").glob("*.png"))[0]))
    for t in range(6):
        cv2.imwrite(str(parked / f"f{t:02d}.png"), frame)
    assert any("barely moves" in w for w in _warnings_of(list_images(parked)))
    flat = tmp_path / "flat"
    flat.mkdir()
    for t in range(6):
        cv2.imwrite(str(flat / f"f{t:02d}.png"), np.full((H, W, 3), 90 + t, np.uint8))
    assert any("do not match" in w for w in _warnings_of(list_images(flat)))
    shuffled = tmp_path / "shuffled"
    shuffled.mkdir()
    order = [0, 6, 1, 5, 2, 7, 3, 8, 4, 9]
    ten, _ = write_sequence(tmp_path / "ten", 10)
    for t, k in enumerate(order):
        frame = cv2.imread(str(tmp_path / "ten" / ten.names[k]))
        cv2.imwrite(str(shuffled / f"f{t:02d}.png"), frame)
    assert any("temporal order" in w for w in _warnings_of(list_images(shuffled)))


def test_a_jittering_hand_held_camera_is_not_taken_for_shuffled_frames(shared_data):
    # DAVIS goat's frames 24-35 (tuning split): the hand-held camera's motion reverses at
    # about two in five steps, as shuffled frames' does, but adjacent frames look alike
    folder = shared_data / "davis" / "goat" / "images"
    if not folder.is_dir():
        pytest.skip(f"DAVIS goat not in {shared_data}")
    sequence = list_images(folder)
    window = dataclasses.replace(sequence, names=sequence.names[24:36],
                                 sizes=sequence.sizes[24:36])
    segmenter = GeometrySegmenter()
    list(segmenter.segment(window))
    floor = segmenter._prompt_options.min_dominant_motion * segmenter._scale
    assert reversals(segmenter._drift, floor) > 1 / 3  # measured 0.375
    assert segmenter._likeness_ratio() < 0.65  # measured 0.57; shuffled about 1
    assert not any("temporal order" in w for w in segmenter._sequence_warnings(12))
    order = (0, 6, 1, 7, 2, 8, 3, 9, 4, 10, 5, 11)
    shuffled = dataclasses.replace(window, names=[window.names[k] for k in order],
                                   sizes=[window.sizes[k] for k in order])
    assert any("temporal order" in w for w in _warnings_of(shuffled))
