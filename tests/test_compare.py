"""colmask compare without running the pipeline: planning, reuse, failures, tables, figures.

Method folders are written by hand in the ``colmask run`` layout (tiny masks,
a text COLMAP model, stage reports), so every number below is known.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from colmask import plugins
from colmask.compare import figures as compare_figures
from colmask.compare import methods as compare
from colmask.compare import report as compare_report
from colmask.compare import tables as compare_tables
from colmask.errors import ColmaskError, UnknownComponentError
from colmask.files import write_json
from colmask.hookspecs import hookimpl
from colmask.interfaces import Segmenter, option
from colmask.io.mask_files import write_mask
from colmask.pipeline.state import RunOptions

W, H = 16, 12
NAMES = [f"frame_{i:04d}.jpg" for i in range(4)]
#: camera centres of the reference model, world frame
CENTRES = np.array([[0.0, 0, -5], [1, 0, -5], [1, 1, -5.5], [0, 1, -4.5]])


# ---------------------------------------------------------------- fixtures


def _write_model(folder: Path, centres: np.ndarray) -> Path:
    """A text COLMAP model: identity rotations, camera centres ``centres``."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(f"1 PINHOLE {W} {H} 20 20 8 6\n")
    lines = []
    for i, (name, c) in enumerate(zip(NAMES, centres, strict=True)):
        t = -c  # R = I: t = -R c
        lines += [f"{i + 1} 1 0 0 0 {t[0]} {t[1]} {t[2]} 1 {name}", ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("")
    return folder


def _gt_occluder() -> np.ndarray:
    occ = np.zeros((H, W), bool)
    occ[2:4, 2:6] = True  # 8 px
    return occ


def _border() -> np.ndarray:
    border = np.zeros((H, W), bool)
    border[:, 0] = True
    return border


@pytest.fixture
def images(tmp_path) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in NAMES:
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    return folder


@pytest.fixture
def gt(tmp_path) -> Path:
    gt = tmp_path / "gt"
    for name in NAMES:
        write_mask(gt / "masks" / f"{name}.png", ~(_gt_occluder() | _border()))
    write_mask(gt / "camera_mask.png", ~_border())
    _write_model(gt / "sparse", CENTRES)
    return gt


def _method_folder(work: Path, options: RunOptions, *, occluder: np.ndarray, prompts=(),
                   centres: np.ndarray | None = None, seconds=None) -> Path:
    """A finished `colmask run` folder with the reports compare reads."""
    for name in NAMES:
        write_mask(work / "masks" / f"{name}.png", ~(occluder | _border()))
    per_image = [{"image": n, "prompts": [list(p) for p in prompts], "screening": "accepted",
                  "foreground_ratio": float(occluder.mean()), "raw_foreground_ratio": 0.25}
                 for n in NAMES]
    write_json(work / "masks" / "prompts.json", {"segmenter": options.segmenter,
                                                 "images": per_image})
    write_json(work / "masks" / "masks_report.json", {"images": 4, "seconds": {"total": 0.5}})
    graph = {"images": 4, "components": 1, "largest_component": 4, "verified_edges": 5,
             "weighted_inlier_ratio": 0.9,
             "weakest_boundary": {"index": 1, "after": NAMES[1], "verified_edges": 2,
                                  "weighted_inlier_ratio": 0.8},
             "boundaries": [{"index": k, "after": NAMES[k], "verified_edges": 3 - (k == 1),
                             "weighted_inlier_ratio": 0.9} for k in range(3)]}
    write_json(work / "sfm" / "sfm_report.json", {
        "registered_images": 4, "points3D": 120, "mean_track_length": 3.5,
        "mean_reprojection_error_px": 0.7, "sfm_seconds": 12.0, "two_view_graph": graph})
    if centres is not None:
        _write_model(work / "sfm" / "sparse" / "0", centres)
    seconds = seconds or {"frontend": 0.5, "sfm": 12.0, "depth": 30.0, "fusion": 4.0}
    write_json(work / "run_report.json", {
        "images": 4, "seconds": {**seconds, "total": sum(seconds.values())},
        "seconds_per_image": sum(seconds.values()) / 4, "registered_images": 4,
        "points3D": 120, "points": 1000, "peak_rss_mib": 300.0, "gpu_peak_mib": None,
        "output_gib": 0.001, "options": compare._as_json(options)})
    return work


# ---------------------------------------------------------------- planning


def test_plan_one_method_per_segmenter_with_shared_settings(gt):
    base = RunOptions(sfm_preset="fast", mvs_preset="fast")
    methods = compare.plan(["none", "gt"], base, gt=gt)
    assert [m.label for m in methods] == ["none", "gt"]
    none, truth = (m.options for m in methods)
    assert truth.segmenter == "folder"
    assert truth.segmenter_options == {"masks_from": str((gt / "masks").resolve())}
    # only the mask generator differs
    assert replace(truth, segmenter="none", segmenter_options=None) == none


def test_plan_stage_ablation_is_table5(gt):
    methods = compare.plan(["gt"], RunOptions(), gt=gt, ablation="stages")
    switches = [(m.label, m.options.sparse_masks, m.options.dense_masks) for m in methods]
    assert switches == [("no mask", False, False), ("gt sparse only", True, False),
                        ("gt dense only", False, True), ("gt full", True, True)]
    assert methods[0].options.segmenter == "none"
    assert {m.slug for m in methods} == {"no-mask", "gt-sparse-only", "gt-dense-only", "gt-full"}


def test_grid_ablation_needs_a_prompt_based_segmenter():
    with pytest.raises(ColmaskError, match="prompt-based"):
        compare.plan(["folder"], RunOptions(), ablation="grid")
    with pytest.raises(ColmaskError, match="other than 'none'"):
        compare.plan(["none"], RunOptions(), ablation="grid")


def test_plan_grid_ablation_on_a_prompt_segmenter():
    name = "fake-prompter"

    class Prompter(Segmenter):
        @dataclass(frozen=True, kw_only=True)
        class Options:
            grid: bool = option(True, "the grid test")
            preset: str = option("paper", "preset")

        def segment(self, sequence):
            return iter(())

    Prompter.name = name
    plugin = _Plugin(Prompter)
    with _registered(plugin):
        methods = compare.plan([name], RunOptions(), ablation="grid")
    assert [(m.label, m.options.segmenter_options) for m in methods] == [
        (f"{name} grid", {"grid": True}), (f"{name} no grid", {"grid": False})]


def test_unknown_segmenter_lists_installed_and_the_plugin_package():
    with pytest.raises(UnknownComponentError) as err:
        compare.plan(["none", "text-prompt"], RunOptions())
    message = str(err.value)
    assert "'text-prompt'" in message and "none" in message and "folder" in message
    assert "pip install ./plugins/colmask-text" in message


def test_gt_needs_a_gt_folder(tmp_path):
    with pytest.raises(ColmaskError, match="--gt"):
        compare.plan(["gt"], RunOptions())
    with pytest.raises(ColmaskError, match="masks"):
        compare.plan(["gt"], RunOptions(), gt=tmp_path)


def test_options_for_a_segmenter_not_compared_are_refused():
    with pytest.raises(ColmaskError, match="yolo-box"):
        compare.plan(["none"], RunOptions(), segmenter_options={"yolo-box": {"conf": 0.1}})


def test_a_finished_method_with_other_settings_is_not_reused(tmp_path):
    method = compare.Method("none", RunOptions(segmenter="none", mvs_preset="fast"))
    work = _method_folder(tmp_path / "m", method.options, occluder=np.zeros((H, W), bool))
    assert compare.method_state(work, method) == "finished"
    other = compare.Method("none", replace(method.options, mvs_preset="paper"))
    with pytest.raises(ColmaskError, match="mvs_preset"):
        compare.method_state(work, other)
    (work / ".colmask-incomplete").touch()
    assert compare.method_state(work, other) == "partial"
    assert compare.method_state(tmp_path / "missing", method) == "new"


# ---------------------------------------------------------------- failures and reuse


class _Plugin:
    def __init__(self, cls):
        self.cls = cls

    @hookimpl
    def register_segmenters(self, register):
        register(self.cls)


class _registered:
    def __init__(self, plugin):
        self.plugin = plugin

    def __enter__(self):
        plugins.get_plugin_manager().register(self.plugin, name=f"test-{self.plugin.cls.name}")
        plugins.invalidate()

    def __exit__(self, *exc):
        plugins.get_plugin_manager().unregister(self.plugin)
        plugins.invalidate()


class Exploding(Segmenter):
    name = "exploding"

    def segment(self, sequence):
        raise RuntimeError("model file is corrupt\nsecond line of detail")


def test_one_failing_method_keeps_the_others_and_a_rerun_reuses_them(tmp_path, images, gt):
    report = tmp_path / "report"
    base = RunOptions(sfm_preset="fast", mvs_preset="fast")
    none = compare.plan(["none"], base)[0]
    # an earlier comparison left a finished `none` run
    _method_folder(report / "methods" / "none", none.options, occluder=np.zeros((H, W), bool),
                   centres=CENTRES)
    write_json(report / "compare.json", {"images": str(images.resolve()), "methods": []})
    with _registered(_Plugin(Exploding)):
        out = compare.compare(images, report, ["none", "exploding"], gt=gt, base=base)
    summary = json.loads((out / "compare.json").read_text())
    status = {m["label"]: (m["status"], m["reason"]) for m in summary["methods"]}
    assert status["none"] == ("reused", None)
    assert status["exploding"] == ("failed", "RuntimeError: model file is corrupt")
    # the reused method still has its rows
    rows = summary["tables"]["sparse"]["rows"]
    assert [r["method"] for r in rows] == ["none"]
    assert rows[0]["fraction_registered"] == 1.0
    text = (out / "report.md").read_text()
    assert "- **exploding** (segmenter `exploding`): failed: RuntimeError: model file is corrupt" \
        in text
    assert not (out / ".colmask-incomplete").exists()


def test_a_report_of_another_image_folder_is_refused(tmp_path, images):
    report = tmp_path / "report"
    write_json(report / "compare.json", {"images": "/elsewhere", "methods": []})
    with pytest.raises(ColmaskError, match="another image folder"):
        compare.compare(images, report, ["none"])


def test_a_folder_that_is_not_a_report_is_refused(tmp_path, images):
    report = tmp_path / "report"
    report.mkdir()
    (report / "notes.txt").write_text("mine")
    with pytest.raises(ColmaskError, match="--overwrite"):
        compare.compare(images, report, ["none"])


# ---------------------------------------------------------------- tables


def test_mask_row_counts_the_occluder_class_without_the_border(tmp_path, gt):
    pred = np.zeros((H, W), bool)
    pred[2:4, 4:8] = True  # 4 px on the GT occluder, 4 px beside it
    pred[:, 0] = True  # on the border: excluded, shared by every method
    work = _method_folder(tmp_path / "m", RunOptions(), occluder=pred)
    row = compare_tables.mask_row(work, gt)
    # TP 4, FP 4, FN 4 per image
    assert row["mIoU"] == pytest.approx(4 / 12)
    assert row["mDice"] == pytest.approx(8 / 16)
    assert row["mPrecision"] == pytest.approx(0.5)
    assert row["n_images"] == 4
    assert compare_tables.mask_row(work, None) is None


def test_sparse_runtime_graph_and_stage_rows(tmp_path, gt):
    options = RunOptions(sparse_masks=True, dense_masks=False)
    shifted = CENTRES * 2.0 + np.array([3.0, -1.0, 0.5])  # a Sim(3) of the GT cameras
    work = _method_folder(tmp_path / "m", options, occluder=_gt_occluder(), centres=shifted)
    sparse = compare_tables.sparse_row(work, gt)
    assert sparse["registered_images"] == 4 and sparse["points3D"] == 120
    assert sparse["fraction_registered"] == 1.0
    assert sparse["rotation_error_deg"] == pytest.approx(0.0, abs=1e-4)
    assert sparse["center_error_rel"] == pytest.approx(0.0, abs=1e-6)
    runtime = compare_tables.runtime_row(work)
    assert runtime["total"] == pytest.approx(46.5) and runtime["depth"] == 30.0
    stages = compare_tables.stages_row(work)
    assert (stages["sfm_mask"], stages["mvs_mask"]) == ("Yes", "No")
    assert stages["total"] == pytest.approx(46.0)  # Table 5 leaves the front end out
    graph = compare_tables.graph_row(work)
    assert (graph["weakest_after"], graph["weakest_edges"]) == (NAMES[1], 2)
    assert compare_tables.runtime_row(tmp_path / "nothing") is None


def test_grid_row_is_table6(tmp_path, gt):
    work = _method_folder(tmp_path / "m", RunOptions(), occluder=_gt_occluder(),
                          prompts=[(3, 3), (4, 2)])
    row = compare_tables.grid_row(work, gt)
    assert row["prompts"] == 8  # 2 per image, 4 images
    assert row["raw_foreground_ratio"] == pytest.approx(0.25)
    assert row["retained_masks"] == 4
    assert row["mIoU"] == pytest.approx(1.0)
    assert row["frontend"] == 0.5


def test_camera_alignment_recovers_a_known_similarity(tmp_path):
    angle = np.radians(30)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                  [0, 0, 1]])
    s, t = 0.5, np.array([1.0, 2.0, 3.0])
    ref = _write_model(tmp_path / "ref", CENTRES)
    # the model's frame: x_model = R^T (x_ref - t) / s, so ref_from_model = [s R | t]
    model = _write_model(tmp_path / "model", (CENTRES - t) @ R / s)
    sim = compare_tables.camera_alignment(model, ref)
    np.testing.assert_allclose(sim, np.hstack([s * R, t[:, None]]), atol=1e-6)
    few = _write_model(tmp_path / "few", CENTRES)
    (few / "images.txt").write_text(f"1 1 0 0 0 0 0 5 1 {NAMES[0]}\n\n")
    assert compare_tables.camera_alignment(few, ref) is None


def test_transform_cloud_moves_points_and_rotates_normals(tmp_path):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.array([[1.0, 0, 0], [0, 1, 0]]))
    cloud.normals = o3d.utility.Vector3dVector(np.array([[1.0, 0, 0], [0, 0, 1]]))
    src = tmp_path / "cloud.ply"
    o3d.io.write_point_cloud(str(src), cloud)
    sim = np.array([[0.0, -2, 0, 1], [2, 0, 0, 0], [0, 0, 2, 0]])  # 2 x (90 deg about z) + x
    out = compare_tables.transform_cloud(src, tmp_path / "out.ply", sim)
    moved = o3d.io.read_point_cloud(str(out))
    np.testing.assert_allclose(np.asarray(moved.points), [[1, 2, 0], [-1, 0, 0]], atol=1e-9)
    np.testing.assert_allclose(np.asarray(moved.normals), [[0, 1, 0], [0, 0, 1]], atol=1e-9)


def test_markdown_table_drops_columns_no_row_has():
    rows = [{"method": "a", "mIoU": 0.5, "mDice": None}, {"method": "b", "mIoU": None}]
    text = compare_tables.to_markdown(rows, [("mIoU", "mIoU"), ("mDice", "mDice")])
    assert text.splitlines()[0] == "| Method | mIoU |"
    assert text.splitlines()[3] == "| b | — |"


# ---------------------------------------------------------------- figures


def test_pick_frames_spreads_over_the_sequence():
    assert compare_figures.pick_frames(24) == [4, 12, 20]
    assert compare_figures.pick_frames(2) == [0, 1]
    assert compare_figures.pick_frames(0) == []


def test_mask_sheet_tints_each_methods_invalid_pixels(tmp_path, images):
    from colmask.images import list_images

    sequence = list_images(images)
    occluder = np.zeros((H, W), bool)
    occluder[5:9, 5:9] = True
    write_mask(tmp_path / "a" / f"{NAMES[1]}.png", ~occluder)
    write_mask(tmp_path / "b" / f"{NAMES[1]}.png", np.ones((H, W), bool))
    sheet = compare_figures.mask_sheet(sequence, {"a": tmp_path / "a", "b": tmp_path / "b"},
                                       [1])
    cap = 22
    assert sheet.shape == (H + cap, 2 * W, 3)
    image = sequence.read(1)
    tile_a, tile_b = sheet[cap:, :W], sheet[cap:, W:]
    np.testing.assert_array_equal(tile_b, image)  # nothing masked: the bare image
    inside = tile_a[6:8, 6:8].astype(int)
    assert (inside[..., 0] > image[6:8, 6:8, 0].astype(int) - 1).all()  # red tint
    np.testing.assert_array_equal(tile_a[0:3, 0:3], image[0:3, 0:3])


def test_prompt_sheet_draws_prompts_blue_and_skips_methods_without_prompts(images):
    from colmask.images import list_images

    sequence = list_images(images)
    with_prompts = {"images": [{"image": NAMES[0], "prompts": [[8.0, 6.0]],
                                "outliers": [[2.0, 2.0]]}]}
    without = {"images": [{"image": NAMES[0], "prompts": []}]}
    sheet = compare_figures.prompt_sheet(sequence, {"geo": with_prompts, "none": without}, [0])
    cap = 22
    assert sheet.shape == (H + cap, W, 3)  # one column: `none` has no prompts
    assert tuple(sheet[cap + 6, 8]) == compare_figures.PROMPT_RGB
    assert tuple(sheet[cap + 2, 2]) == compare_figures.OUTLIER_RGB
    assert compare_figures.prompt_sheet(sequence, {"none": without}, [0]) is None


def test_cloud_sheet_renders_every_cloud_from_one_view():
    from colmask.reports.figures import overview_view

    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-5, 5, (2000, 2)), np.zeros(2000)])
    floater = np.column_stack([rng.uniform(-0.5, 0.5, (300, 2)), np.full(300, 3.0)])
    view = overview_view(ground, size=(120, 90), viewer=np.array([0, 0, 10.0]))
    red = np.tile([[255, 0, 0]], (300, 1)).astype(np.uint8)
    grey = np.full((2000, 3), 128, np.uint8)
    sheet = compare_figures.cloud_sheet(
        {"clean": (ground, grey), "floaters": (np.vstack([ground, floater]),
                                               np.vstack([grey, red]))},
        view, size=(120, 90))
    cap = 22
    clean, dirty = sheet[cap:, :120], sheet[cap:, 120:]
    is_red = np.all(dirty == (255, 0, 0), axis=-1)
    assert is_red.sum() > 20 and not np.all(clean == (255, 0, 0), axis=-1).any()
    # the same view: the ground lands on the same pixels in both
    np.testing.assert_array_equal(np.all(clean == 128, -1) & ~is_red,
                                  np.all(dirty == 128, -1) & ~is_red)


def test_local_view_frames_the_scene_around_the_focus(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(2)
    scene = np.column_stack([rng.uniform(-50, 50, (20000, 2)), np.zeros(20000)])
    hook = np.array([20.0, -10.0, 8.0]) + rng.normal(0, 0.3, (30, 3))
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.vstack([np.zeros((30, 3)), hook]))
    o3d.io.write_point_cloud(str(tmp_path / "occluder.ply"), cloud)
    focus = compare_figures.occluder_focus(
        tmp_path / "occluder.ply", {"frames": 2, "occluder_ply": {"points_per_frame": 30}})
    np.testing.assert_allclose(focus, hook)  # frame 1 of 2: rows 30..59
    K, cam_from_world = compare_figures.local_view(scene, focus, (200, 150), None)
    centre = cam_from_world @ np.array([20.0, -10.0, 0.0, 1.0])
    u, v = (K @ centre)[:2] / centre[2]
    assert abs(u - 100) < 20 and abs(v - 75) < 20
    far = cam_from_world @ np.array([-40.0, 40.0, 0.0, 1.0])
    u_far = (K @ far)[0] / far[2]
    assert not 0 <= u_far < 200 or not 0 <= (K @ far)[1] / far[2] < 150  # cropped away


def test_runtime_charts_have_a_bar_per_method_and_stage():
    rows = [{"method": "a", "frontend": 1.0, "sfm": 2.0, "depth": 3.0, "fusion": 1.0,
             "total": 7.0}, {"method": "b", "total": 3.0}]
    total, stages = compare_figures.runtime_charts(rows)
    assert total.shape[0] == 20 + 28 * 2 and stages.shape[0] == 20 + 28 * 8


# ---------------------------------------------------------------- the report


def test_report_has_every_table_and_embeds_every_figure(tmp_path, images, gt):
    report = tmp_path / "report"
    statuses = []
    for label, occ, prompts in (("none", np.zeros((H, W), bool), ()),
                                ("geo", _gt_occluder(), [(3.0, 3.0)])):
        options = RunOptions(segmenter=label)
        _method_folder(report / "methods" / label, options, occluder=occ, prompts=prompts,
                       centres=CENTRES)
        statuses.append({"label": label, "slug": label, "work": f"methods/{label}",
                         "status": "ok", "reason": None, "options": compare._as_json(options)})
    statuses.append({"label": "broken", "slug": "broken", "work": "methods/broken",
                     "status": "failed", "reason": "ColmaskError: no model",
                     "options": compare._as_json(RunOptions(segmenter="broken"))})
    out = compare_report.build(images, report, statuses, gt=gt, ablation="stages",
                               tolerances=None)
    assert set(out["tables"]) >= {"stages", "masks", "sparse", "graph", "runtime"}
    assert [r["method"] for r in out["tables"]["masks"]["rows"]] == ["none", "geo"]
    assert out["tables"]["masks"]["rows"][1]["mIoU"] == pytest.approx(1.0)
    assert set(out["figures"]) >= {"figures/masks.png", "figures/prompts.png",
                                   "figures/two_view_graph.png", "figures/runtime_total.png"}
    text = (report / "report.md").read_text()
    for src in out["figures"]:
        assert f"]({src})" in text and (report / src).is_file()
    assert "failed: ColmaskError: no model" in text
    html = (report / "report.html").read_text()
    assert html.count('<img src="data:image/png;base64,') == len(out["figures"])
    assert 'src="figures/' not in html  # nothing left to load from beside the page


def _write_ply(path: Path, points: np.ndarray) -> Path:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(points)
    cloud.colors = o3d.utility.Vector3dVector(np.full((len(points), 3), 0.5))
    path.parent.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(path), cloud)
    return path


def test_clouds_from_different_sfm_frames_meet_in_the_gt_frame(tmp_path, images, gt):
    import open3d as o3d

    rng = np.random.default_rng(3)
    scene = np.column_stack([rng.uniform(-1, 2, (500, 2)), np.zeros(500)])
    _write_ply(gt / "scene.ply", scene)
    s, t = 3.0, np.array([10.0, -4.0, 2.0])  # each SfM run has its own gauge
    report, statuses = tmp_path / "report", []
    for label, scale, shift in (("a", 1.0, np.zeros(3)), ("b", s, t)):
        work = _method_folder(report / "methods" / label, RunOptions(), occluder=_gt_occluder(),
                              centres=CENTRES * scale + shift)
        _write_ply(work / "cloud.ply", scene * scale + shift)
        statuses.append({"label": label, "slug": label, "work": f"methods/{label}",
                         "status": "ok", "reason": None,
                         "options": compare._as_json(RunOptions())})
    out = compare_report.build(images, report, statuses, gt=gt, ablation=None, tolerances=None)
    for label in ("a", "b"):
        aligned = np.asarray(o3d.io.read_point_cloud(str(report / "aligned" / f"{label}.ply"))
                             .points)
        np.testing.assert_allclose(aligned, scene, atol=1e-6)
    assert "figures/clouds.png" in out["figures"]
    assert "ground truth frame" in out["alignment"]
    sheet = cv2.imread(str(report / "figures" / "clouds.png"))
    half = sheet.shape[1] // 2
    np.testing.assert_array_equal(sheet[22:, :half], sheet[22:, half:])  # the same picture


def test_dense_table_counts_floaters_against_the_no_mask_run(tmp_path, images, gt):
    rng = np.random.default_rng(4)
    scene = np.column_stack([rng.uniform(-1, 2, (3000, 2)), np.zeros(3000)])
    hook = np.array([0.5, 0.5, -2.0]) + rng.normal(0, 0.02, (200, 3))
    _write_ply(gt / "scene.ply", scene)
    _write_ply(gt / "occluder.ply", hook)
    report, statuses = tmp_path / "report", []
    for label, cloud in (("none", np.vstack([scene, hook[:40]])), ("geo", scene[::2])):
        work = _method_folder(report / "methods" / label, RunOptions(), occluder=_gt_occluder(),
                              centres=CENTRES * 2.0)  # another gauge again
        _write_ply(work / "cloud.ply", cloud * 2.0)
        statuses.append({"label": label, "slug": label, "work": f"methods/{label}",
                         "status": "ok", "reason": None,
                         "options": compare._as_json(RunOptions())})
    out = compare_report.build(images, report, statuses, gt=gt, ablation=None,
                               tolerances=(0.01, 0.05, 0.5))
    rows = {r["method"]: r for r in out["tables"]["dense"]["rows"]}
    assert rows["none"]["occluder_floaters"] == 40 and rows["geo"]["occluder_floaters"] == 0
    assert rows["geo"]["floaters_removed"] == 1.0 and rows["none"]["floaters_removed"] == 0.0
    assert rows["geo"]["accuracy@0.05"] == 1.0
    assert rows["none"]["accuracy@0.05"] == pytest.approx(3000 / 3040)
    assert rows["geo"]["completeness@0.01"] < rows["none"]["completeness@0.01"] == 1.0
    text = (report / "report.md").read_text()
    assert "Acc. / compl. / F1 @ 0.05 m" in text
    geo_line = next(line for line in text.splitlines() if line.startswith("| geo | 1.000 / "))
    assert "| 0 | 1.0000 |" in geo_line  # no floaters, all removed
    assert "clouds_local.png" not in text  # no meta.json: no hook position to crop around


# ---------------------------------------------------------------- devices


class ModelSegmenter(Segmenter):
    """Stands for a segmenter that runs a model: it takes a device."""

    name = "test-model"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        device: str = option("cpu", "where the model runs")

    def segment(self, sequence):
        return iter(())


def test_cli_mvs_device_and_segmenter_device_are_separate_flags(tmp_path):
    from colmask.cli import build_parser
    from colmask.cli.compare import base_options

    parse = build_parser().parse_args
    cmd = ["compare", str(tmp_path), "-o", str(tmp_path / "r"), "--segmenters", "none"]
    mvs = parse([*cmd, "--mvs-device", "cuda:1"])
    assert base_options(mvs).device == "cuda:1" and mvs.device is None
    seg = parse([*cmd, "--device", "cuda"])
    assert base_options(seg).device == "cpu" and seg.device == "cuda"


def test_device_goes_to_the_segmenters_that_run_a_model(gt):
    with _registered(_Plugin(ModelSegmenter)):
        methods = compare.plan(["none", "test-model", "gt"], RunOptions(device="cuda:1"), gt=gt,
                               device="cuda")
        by_label = {m.label: m.options for m in methods}
        assert by_label["test-model"].segmenter_options == {"device": "cuda"}
        assert by_label["none"].segmenter_options is None  # runs no model: no device
        assert "device" not in by_label["gt"].segmenter_options
        assert {o.device for o in by_label.values()} == {"cuda:1"}  # the MVS device, shared
        # a segmenter's own device option wins over --device
        own = compare.plan(["test-model"], RunOptions(), device="cuda",
                           segmenter_options={"test-model": {"device": "cuda:2"}})
        assert own[0].options.segmenter_options == {"device": "cuda:2"}


def test_device_without_a_segmenter_that_runs_a_model_names_mvs_device(tmp_path, images,
                                                                      capsys):
    with pytest.raises(ColmaskError, match="--mvs-device"):
        compare.plan(["none", "geometry"], RunOptions(), device="cuda")
    from colmask.cli import main

    report = tmp_path / "r"
    code = main(["compare", str(images), "-o", str(report), "--segmenters", "none",
                 "--device", "cuda"])
    err = capsys.readouterr().err
    assert code == 2 and "--mvs-device" in err and err.count("\n") == 1
    assert not report.exists()  # refused before any work


def test_a_finished_method_is_reused_on_another_device(tmp_path):
    """The devices change how fast a method runs, not what it writes (pipeline.SPEED_ONLY)."""
    with _registered(_Plugin(ModelSegmenter)):
        method = compare.Method("test-model", RunOptions(
            segmenter="test-model", segmenter_options={"device": "cpu"}))
        work = _method_folder(tmp_path / "m", method.options, occluder=np.zeros((H, W), bool))
        other = compare.Method("test-model", replace(
            method.options, device="cuda", segmenter_options={"device": "cuda"}))
        assert compare.method_state(work, other) == "finished"


# ---------------------------------------------------------------- command line


def test_cli_unknown_segmenter_exits_2_with_one_line(tmp_path, images, capsys):
    from colmask.cli import main

    code = main(["compare", str(images), "-o", str(tmp_path / "r"), "--segmenters",
                 "none,text-prompt"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    installed = err[0].split("installed: ")[1]
    assert "folder" in installed and "none" in installed and "plugins/colmask-text" in err[0]
    assert not (tmp_path / "r").exists()  # refused before anything was written


def test_cli_segmenter_options_need_a_segmenter_prefix():
    from colmask.cli.compare import parse_segmenter_options

    assert parse_segmenter_options(["geometry:grid=false", "geometry:preset=fast"]) == {
        "geometry": {"grid": False, "preset": "fast"}}
    with pytest.raises(ColmaskError, match="SEGMENTER:KEY=VALUE"):
        parse_segmenter_options(["grid=false"])
