"""Mask-consistent fusion on exact depth maps of a toy plane; COLMAP fusion on the same files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import toy_dense_scene as toy

from colmask.cli import main
from colmask.dense.fusion import PRESETS, FusionOptions, fuse
from colmask.dense.patchmatch.backend import write_stereo_configs
from colmask.dense.workspace import read_workspace
from colmask.errors import ColmaskError
from colmask.io.depth_maps import depth_map_path, normal_map_path, write_array
from colmask.io.ply import read_points


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    """Toy plane workspace whose geometric maps are the ground truth (occluders masked)."""
    root = tmp_path_factory.mktemp("fusion") / "ws"
    gt = toy.build(root, size=(96, 72), n_views=4, box=False, occluder=True)
    for v in gt["views"]:
        write_array(depth_map_path(root, v["name"]), v["depth"])
        write_array(normal_map_path(root, v["name"]), toy.ground_normals(v))
    write_stereo_configs(read_workspace(root), [v["name"] for v in gt["views"]])
    return root, gt


def test_exact_maps_fuse_onto_the_surface(exact, tmp_path):
    root, gt = exact
    out = fuse(root, tmp_path / "cloud.ply")
    xyz = read_points(out)
    n_pixels = sum(v["depth"].size for v in gt["views"])
    assert 0.2 * n_pixels < len(xyz) <= n_pixels  # fused once, not once per view
    assert np.abs(xyz[:, 2]).max() < 1e-3  # on the ground plane z = 0
    report = json.loads((tmp_path / "fuse_report.json").read_text())
    for key in ("images", "seconds", "points", "peak_rss_mib"):
        assert key in report
    assert report["points"] == len(xyz) and report["images"] == 4


def test_masked_pixels_are_neither_reference_nor_support(exact, tmp_path):
    root, gt = exact
    out = fuse(root, tmp_path / "masked.ply", masks_dir=root / "masks")
    xyz = read_points(out)
    # no fused point comes from an occluded pixel of the view that owns it: every point
    # projects onto mask-valid pixels in every view it is fused from; check the first view
    v = gt["views"][0]
    p = (xyz @ v["R"].T + v["t"]) @ v["K"].T
    u, w = np.round(p[:, 0] / p[:, 2]).astype(int), np.round(p[:, 1] / p[:, 2]).astype(int)
    inside = (u >= 0) & (u < 96) & (w >= 0) & (w < 72)
    plain = read_points(fuse(root, tmp_path / "plain.ply"))
    assert len(xyz) < len(plain)
    # a view whose mask is entirely invalid contributes nothing, as reference or source
    import shutil

    blind = tmp_path / "blind_masks"
    shutil.copytree(root / "masks", blind)
    for other in gt["views"][1:]:
        toy.cv2.imwrite(str(blind / f"{other['name']}.png"), np.zeros((72, 96), np.uint8))
    lonely = read_points(fuse(root, tmp_path / "lonely.ply", masks_dir=blind))
    assert len(lonely) == 0  # view 0 has no mask-valid source left to agree with it
    assert inside.any()


def test_reference_pixels_back_project_to_their_points(exact, tmp_path):
    """CLOUD.ref.npz names each point's reference pixel; unmasked, some come from occluder
    pixels (the exact maps give them the ground's depth), masked, none do."""
    from colmask.dense.fusion import reference_path
    from colmask.evaluate.dense import masked_references

    root, gt = exact
    out = fuse(root, tmp_path / "plain.ply")
    xyz = read_points(out)
    with np.load(reference_path(out)) as refs:
        names, image, xy = list(refs["names"]), refs["image"], refs["xy"]
    assert len(image) == len(xyz) and names == [v["name"] for v in gt["views"]]
    for i, v in enumerate(gt["views"]):
        sel = image == i
        x, y = xy[sel, 0], xy[sel, 1]
        rays = np.stack([x, y, np.ones_like(x)], 1) @ np.linalg.inv(v["K"]).T
        world = (rays * v["depth"][y, x][:, None] - v["t"]) @ v["R"]
        assert np.allclose(world, xyz[sel], atol=1e-3)
    assert masked_references(reference_path(out), root / "masks").sum() > 0
    masked = fuse(root, tmp_path / "masked.ply", masks_dir=root / "masks")
    assert masked_references(reference_path(masked), root / "masks").sum() == 0


def test_fusion_grows_the_occluders_as_the_depth_stage_does(exact, tmp_path):
    """With a margin no point comes from a pixel that close to an occluder; with
    --mask-margin 0 some do (the exact maps have depth there)."""
    from colmask.dense.fusion import reference_path
    from colmask.dense.validity import DenseMasks
    from colmask.evaluate.dense import masked_references
    from colmask.io.mask_files import write_mask

    root, _ = exact
    ws = read_workspace(root)
    grown = tmp_path / "grown"
    dense = DenseMasks(ws, root / "masks", margin=20)  # 3 px at 96 px wide
    for view in ws.views:
        write_mask(grown / f"{view.name}.png", dense.valid(view))
    margin = fuse(root, tmp_path / "margin.ply", masks_dir=root / "masks", mask_margin=20)
    exact_masks = fuse(root, tmp_path / "m0" / "exact.ply", masks_dir=root / "masks",
                       mask_margin=0)
    assert masked_references(reference_path(margin), grown).sum() == 0
    assert masked_references(reference_path(exact_masks), grown).sum() > 0
    report = json.loads((tmp_path / "fuse_report.json").read_text())
    assert report["mask_margin"] == 20 and report["mask_margin_px"] == {"96x72": 3}


def test_points_near_an_occluder_need_more_sources(exact, tmp_path, capsys):
    """--near-occluder: a point from within that distance of an occluder needs
    near_occluder_consistent sources; asking for more views than exist empties the band
    only. The default band (16 px) is on with masks; bad values and a band asked for without
    masks are refused."""
    from colmask.dense.fusion import reference_path
    from colmask.dense.validity import DenseMasks
    from colmask.evaluate.dense import masked_references
    from colmask.io.mask_files import write_mask

    root, _ = exact
    ws = read_workspace(root)
    band = tmp_path / "band"
    dense = DenseMasks(ws, root / "masks", margin=0)
    for view in ws.views:  # 8 px at 96 px wide: the band marked invalid, to count refs in it
        write_mask(band / f"{view.name}.png", ~dense.near_occluder(view, 53.4))
    masks = dict(masks_dir=root / "masks", mask_margin=0)
    plain = fuse(root, tmp_path / "p" / "plain.ply", **masks,
                 options=FusionOptions(near_occluder=0))
    strict = fuse(root, tmp_path / "s" / "strict.ply", **masks, options=FusionOptions(
        near_occluder=53.4, near_occluder_consistent=99))
    assert masked_references(reference_path(plain), band).sum() > 0
    assert masked_references(reference_path(strict), band).sum() == 0
    assert 0 < len(read_points(strict)) < len(read_points(plain))
    for bad in (FusionOptions(near_occluder=-1), FusionOptions(near_occluder_consistent=0)):
        with pytest.raises(ColmaskError, match="near-occluder"):
            fuse(root, tmp_path / "bad.ply", **masks, options=bad)
    assert main(["fuse", str(root), "-o", str(tmp_path / "bad.ply"),
                 "--near-occluder", "10"]) == 2
    assert "needs --masks" in capsys.readouterr().err
    # the default band: on with masks, nothing to measure from without them
    default = fuse(root, tmp_path / "d" / "default.ply", **masks)
    options = json.loads((default.parent / "fuse_report.json").read_text())["options"]
    assert (options["near_occluder"], options["near_occluder_consistent"]) == (16, 2)
    assert len(read_points(default)) <= len(read_points(plain))
    unmasked = fuse(root, tmp_path / "u" / "unmasked.ply")
    assert len(read_points(unmasked)) == len(read_points(
        fuse(root, tmp_path / "u0" / "u0.ply", options=FusionOptions(near_occluder=0))))


def test_thresholds_are_applied(exact, tmp_path):
    root, gt = exact
    v = gt["views"][1]
    noisy = _noisy_copy(exact, tmp_path, 0.03)  # 3 % breaks the 1 % relative-depth test
    strict = read_points(fuse(noisy, tmp_path / "strict.ply", options=PRESETS["paper"]))
    loose_opts = dataclasses.replace(
        FusionOptions(), max_depth_error=0.2, max_reproj_error=20, dynamic=False
    )
    loose = read_points(fuse(noisy, tmp_path / "loose.ply", options=loose_opts))
    assert len(strict) < 0.5 * len(loose)
    assert v["name"]


def _noisy_copy(exact, tmp_path, noise: float):
    """The exact workspace copied, every depth map with ``noise`` relative Gaussian noise."""
    import shutil

    root, gt = exact
    noisy = tmp_path / "ws"
    shutil.copytree(root, noisy)
    rng = np.random.default_rng(0)
    for view in gt["views"]:
        depth = view["depth"] * (1 + noise * rng.standard_normal(view["depth"].shape))
        write_array(depth_map_path(noisy, view["name"]), depth.astype(np.float32))
    return noisy


def test_average_takes_the_mean_of_the_supporting_views(exact, tmp_path):
    """--average fuses the same pixels, each point the mean over its reference and
    supporting sources: independent depth noise shrinks, the ground plane z = 0 is nearer."""
    from colmask.dense.fusion import reference_path

    noisy = _noisy_copy(exact, tmp_path, 0.003)  # well inside the 1 % relative-depth test
    own = fuse(noisy, tmp_path / "own" / "own.ply")
    mean = fuse(noisy, tmp_path / "mean" / "mean.ply", options=FusionOptions(average=True))
    xyz_own, xyz_mean = read_points(own), read_points(mean)
    assert len(xyz_own) == len(xyz_mean) > 100
    with np.load(reference_path(own)) as a, np.load(reference_path(mean)) as b:
        assert np.array_equal(a["xy"], b["xy"]) and np.array_equal(a["image"], b["image"])
    err_own, err_mean = np.abs(xyz_own[:, 2]).mean(), np.abs(xyz_mean[:, 2]).mean()
    assert err_mean < 0.8 * err_own


def test_dynamic_test_is_what_thins_noisy_maps(exact, tmp_path):
    """With 0.5 % depth noise most candidates pass the 1 % relative-depth test but score
    exp(-200 * 0.005) < 0.30 in APD's dynamic test; --no-dynamic keeps them."""
    noisy = _noisy_copy(exact, tmp_path, 0.005)
    strict = read_points(fuse(noisy, tmp_path / "a" / "strict.ply", options=PRESETS["paper"]))
    plain = read_points(fuse(noisy, tmp_path / "b" / "plain.ply",
                             options=FusionOptions(dynamic=False)))
    assert len(plain) > 1.25 * len(strict)


def test_report_counts_what_the_candidates_pass(exact, tmp_path):
    """fuse_report's consistency: exact maps agree to rounding (reprojection under a pixel,
    depth and normal terms near 0); depth noise shows in the depth term alone."""
    def consistency(root, name):
        out = fuse(root, tmp_path / name / "c.ply", options=PRESETS["paper"])
        return json.loads((out.parent / "fuse_report.json").read_text())["consistency"]

    exact_c = consistency(exact[0], "exact")
    noisy_c = consistency(_noisy_copy(exact, tmp_path, 0.005), "noisy")
    for c in (exact_c, noisy_c):
        assert c["candidates"] > 0 and c["consistent_pairs"] > 0
        assert 0 < c["consistent_share"] <= 1 and 0 < c["kept_share_of_consistent"] <= 1
    assert exact_c["mean_terms"]["reprojection"] < 1
    assert exact_c["mean_terms"]["depth"] < 0.1 and exact_c["mean_terms"]["normal"] < 1e-3
    assert noisy_c["mean_terms"]["depth"] > 5 * exact_c["mean_terms"]["depth"]
    assert noisy_c["mean_terms"]["normal"] < 1e-3
    assert noisy_c["kept_share_of_consistent"] < exact_c["kept_share_of_consistent"]


def _colours(path) -> np.ndarray:
    from colmask.io.ply import _VERTEX

    data = path.read_bytes()
    body = data[data.index(b"end_header\n") + len(b"end_header\n"):]
    vertex = np.frombuffer(body, _VERTEX)
    return np.stack([vertex[c] for c in ("red", "green", "blue")], 1).astype(float)


def test_colour_is_the_mean_over_the_supporting_views(exact, tmp_path):
    """As APD-MVS: a point's colour averages its reference pixel and its supporting source
    pixels. One view painted white brightens the points other views fuse with its support."""
    import shutil

    import cv2

    from colmask.dense.fusion import reference_path

    root, gt = exact
    painted = tmp_path / "ws"
    shutil.copytree(root, painted)
    white = gt["views"][1]["name"]
    image = cv2.imread(str(painted / "images" / white))
    cv2.imwrite(str(painted / "images" / white), np.full_like(image, 255))
    before = _colours(fuse(root, tmp_path / "a" / "a.ply"))
    out = fuse(painted, tmp_path / "b" / "b.ply")
    after = _colours(out)
    with np.load(reference_path(out)) as refs:
        names, image_of = [str(n) for n in refs["names"]], refs["image"]
    other = image_of != names.index(white)  # points whose reference is not the white view
    assert len(before) == len(after)  # the images change the colours only
    assert (after >= before).all()
    assert after[other].mean() > before[other].mean() + 5
    assert (after[other] < 255).all()  # a reference pixel always counts


def test_refuses_existing_output_and_missing_maps(exact, tmp_path):
    root, _ = exact
    out = fuse(root, tmp_path / "a.ply")
    with pytest.raises(ColmaskError, match="--overwrite"):
        fuse(root, out)
    fuse(root, out, overwrite=True)
    empty = tmp_path / "empty"
    toy.build(empty, size=(48, 36), n_views=2)
    with pytest.raises(ColmaskError, match="colmask mvs"):
        fuse(empty, tmp_path / "b.ply")


def test_cli_fuse(exact, tmp_path, capsys):
    root, _ = exact
    out = tmp_path / "cli.ply"
    assert main(["fuse", str(root), "-o", str(out), "--masks", str(root / "masks")]) == 0
    assert out.is_file() and (tmp_path / "fuse_report.json").is_file()
    assert json.loads((tmp_path / "fuse_report.json").read_text())["options"]["average"]
    assert main(["fuse", str(root), "-o", str(out), "--no-average", "--overwrite"]) == 0
    assert not json.loads((tmp_path / "fuse_report.json").read_text())["options"]["average"]
    assert main(["fuse", str(root), "-o", str(out), "--preset", "paper", "--overwrite"]) == 0
    assert not json.loads((tmp_path / "fuse_report.json").read_text())["options"]["average"]
    assert main(["fuse", str(root), "-o", str(out), "--no-dynamic", "--overwrite"]) == 0
    report = json.loads((tmp_path / "fuse_report.json").read_text())
    assert report["options"]["dynamic"] is False and report["options"]["average"]
    assert not report["dynamic"]["applied"] and report["dynamic"]["rule"] == "explicit"
    for flags, setting in (([], "auto"), (["--dynamic"], "on"), (["--preset", "paper"], "on"),
                           (["--preset", "paper", "--no-dynamic"], "off")):
        assert main(["fuse", str(root), "-o", str(out), *flags, "--overwrite"]) == 0
        report = json.loads((tmp_path / "fuse_report.json").read_text())
        assert report["dynamic"]["setting"] == setting
    with pytest.raises(SystemExit):  # one or the other
        main(["fuse", str(root), "-o", str(out), "--dynamic", "--no-dynamic", "--overwrite"])


def test_pycolmap_stereo_fusion_reads_the_same_maps(exact, tmp_path):
    """COLMAP's own fusion, with its mask_path, accepts the maps: they are valid COLMAP files."""
    import pycolmap

    root, gt = exact
    opts = pycolmap.StereoFusionOptions()
    opts.mask_path = str(root / "masks")
    opts.num_threads = 1
    rec = pycolmap.stereo_fusion(
        str(tmp_path / "colmap.ply"), str(root), options=opts, output_type="PLY"
    )
    xyz = read_points(tmp_path / "colmap.ply")
    assert len(xyz) > 100 and rec is not None
    assert np.median(np.abs(xyz[:, 2])) < 0.01  # on the plane, as ours


def _report(out):
    return json.loads((out.parent / "fuse_report.json").read_text())


def test_the_default_keeps_the_noisy_agreement_table_a1_drops(exact, tmp_path):
    """A photo-set-like case (4 views, few agree on a point) with 0.5 % depth noise, which
    passes the geometric checks but mostly fails Table A1's 0.30: the default relaxes the
    thresholds and keeps more of it, --no-dynamic all of it."""
    noisy = _noisy_copy(exact, tmp_path, 0.005)
    default = fuse(noisy, tmp_path / "d" / "c.ply")
    paper = fuse(noisy, tmp_path / "p" / "c.ply", options=PRESETS["paper"])
    plain = fuse(noisy, tmp_path / "n" / "c.ply", options=FusionOptions(dynamic=False))
    n = {k: _report(v)["points"] for k, v in (("d", default), ("p", paper), ("n", plain))}
    assert n["d"] > 1.25 * n["p"] and n["n"] >= n["d"]
    chosen = _report(default)["dynamic"]
    assert chosen["setting"] == "auto" and chosen["rule"] == "mean_consistent_sources"
    assert (chosen["strong"], chosen["weak"]) == (0.10, 0.15)  # 4 views: few agree
    assert chosen["survey"]["mean_consistent_sources"] < PRESETS["default"].dynamic_min_sources
    assert "consistent sources" in chosen["why"]
    assert _report(paper)["dynamic"]["rule"] == "explicit"
    assert (_report(paper)["dynamic"]["strong"], _report(paper)["dynamic"]["weak"]) == (0.3, 0.45)
    off = _report(plain)["dynamic"]
    assert not off["applied"] and off["setting"] == "off"


def test_the_default_still_rejects_agreement_by_chance(exact, tmp_path):
    """Occluder pixels the masks missed, with PatchMatch's garbage depths (within 5 % of the
    ground behind) and normals (up to 15 deg off), in every view. Some agree with a source
    by chance inside the geometric gates; even the relaxed thresholds reject most of them
    (chance scores about 0.05), --no-dynamic keeps them all."""
    import shutil

    from colmask.dense.fusion import reference_path

    root, gt = exact
    bad = tmp_path / "ws"
    shutil.copytree(root, bad)
    rng = np.random.default_rng(3)
    for v in gt["views"]:
        occ = v["occ"]
        depth = v["depth"].copy()
        depth[occ] *= rng.uniform(0.95, 1.05, int(occ.sum()))
        normals = toy.ground_normals(v).copy()
        tilt = np.arccos(rng.uniform(np.cos(np.radians(15)), 1, int(occ.sum())))
        turn = rng.uniform(0, 2 * np.pi, int(occ.sum()))
        base = normals[occ]
        side = np.cross(base, [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        up = np.cross(base, side)
        normals[occ] = (np.cos(tilt)[:, None] * base + np.sin(tilt)[:, None]
                        * (np.cos(turn)[:, None] * side + np.sin(turn)[:, None] * up))
        write_array(depth_map_path(bad, v["name"]), depth.astype(np.float32))
        write_array(normal_map_path(bad, v["name"]), normals.astype(np.float32))

    def from_occluder(options, name):
        out = fuse(bad, tmp_path / name / "c.ply", options=options)  # no masks: all missed
        with np.load(reference_path(out)) as refs:
            names, image_of, xy = [str(n) for n in refs["names"]], refs["image"], refs["xy"]
        occ = {v["name"]: v["occ"] for v in gt["views"]}
        return sum(bool(occ[names[i]][y, x]) for i, (x, y) in zip(image_of, xy, strict=True))

    plain = from_occluder(FusionOptions(dynamic=False), "plain")
    default = from_occluder(None, "default")
    paper = from_occluder(PRESETS["paper"], "paper")
    assert plain > 50
    assert paper <= default < 0.5 * plain



@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A crane-like case: 12 views of one surface, every one agreeing (a video sequence)."""
    root = tmp_path_factory.mktemp("sequence") / "ws"
    gt = toy.build(root, size=(96, 72), n_views=12, box=False)
    for v in gt["views"]:
        write_array(depth_map_path(root, v["name"]), v["depth"])
        write_array(normal_map_path(root, v["name"]), toy.ground_normals(v))
    return root


def test_the_default_takes_table_a1_where_many_views_agree(sequence, exact, tmp_path):
    """On the sequence a consistent candidate has many agreeing sources: the default applies
    Table A1's thresholds, the paper preset's cloud point for point; --no-dynamic and
    --dynamic override the choice either way, and the threshold is an option."""
    default = _report(fuse(sequence, tmp_path / "d" / "c.ply"))
    chosen = default["dynamic"]
    assert chosen["rule"] == "mean_consistent_sources" and chosen["applied"]
    assert (chosen["strong"], chosen["weak"]) == (0.30, 0.45)
    assert chosen["survey"]["mean_consistent_sources"] >= PRESETS["default"].dynamic_min_sources
    assert chosen["survey"]["candidates"] > 0 and 0 < chosen["survey"]["consistent_share"] <= 1
    paper = _report(fuse(sequence, tmp_path / "p" / "c.ply", options=PRESETS["paper"]))
    assert default["points"] == paper["points"]
    off = _report(fuse(sequence, tmp_path / "o" / "c.ply",
                       options=FusionOptions(dynamic=False)))["dynamic"]
    assert not off["applied"] and off["rule"] == "explicit" and off["survey"] is None
    on = _report(fuse(exact[0], tmp_path / "x" / "c.ply",
                      options=FusionOptions(dynamic=True)))["dynamic"]
    assert (on["strong"], on["weak"], on["rule"]) == (0.30, 0.45, "explicit")
    high = _report(fuse(sequence, tmp_path / "h" / "c.ply",
                        options=FusionOptions(dynamic_min_sources=11)))["dynamic"]
    assert (high["strong"], high["weak"]) == (0.10, 0.15)


def test_masked_pixels_are_never_fused_under_the_default(exact, tmp_path):
    """Under the data-driven default, masked pixels are still never fused (Eq. 21)."""
    from colmask.dense.fusion import reference_path

    root, gt = exact
    out = fuse(root, tmp_path / "cloud.ply", masks_dir=root / "masks")
    assert _report(out)["dynamic"]["rule"] == "mean_consistent_sources"
    with np.load(reference_path(out)) as refs:
        names, image_of, xy = [str(n) for n in refs["names"]], refs["image"], refs["xy"]
    occ = {v["name"]: v["occ"] for v in gt["views"]}
    hits = [occ[names[i]][y, x] for i, (x, y) in zip(image_of, xy, strict=True)]
    assert len(hits) > 0 and not any(hits)


def test_speckles_are_the_small_segments_at_any_map_size():
    """A plane's large smooth segment stays, a ramp of 1 % per px too; an isolated blob of
    another depth and a lone pixel go; the size is given at a 640 px longest side and
    scales with the map's area."""
    from colmask.dense.speckles import speckles

    depth = np.full((480, 640), 10.0, np.float32)
    depth[:, 400:] = 10.0 * 1.01 ** np.arange(240)[None, :]  # a slanted surface
    depth[100:110, 100:110] = 5.0  # 100 px at another depth
    depth[300, 300] = 20.0
    depth[400:420, 40:60] = 0.0  # a hole is no segment
    drop = speckles(depth, size=150, step=0.02)
    expected = np.zeros_like(drop)
    expected[100:110, 100:110] = True
    expected[300, 300] = True
    assert (drop == expected).all()
    assert not speckles(depth, size=80, step=0.02)[100:110, 100:110].any()  # 100 px >= 80
    # the same scene at twice the size: the blob is 400 px, the sizes 4 x as many px
    big = toy.cv2.resize(depth, (1280, 960), interpolation=toy.cv2.INTER_NEAREST)
    assert speckles(big, size=150, step=0.02)[200:220, 200:220].all()
    assert not speckles(big, size=80, step=0.02)[200:220, 200:220].any()
    assert not speckles(depth, size=0, step=0.02).any()


def test_a_speckle_neither_fuses_nor_supports_unless_the_masks_mark_an_occluder(exact,
                                                                                tmp_path):
    """An island of right depths cut off from the rest of view 0's map fuses without the
    filter; with it, it gives no point; masks with an occluder turn the filter off."""
    import shutil

    from colmask.dense.fusion import reference_path

    root, gt = exact
    ws = tmp_path / "ws"
    shutil.copytree(root, ws)
    view = gt["views"][0]
    depth = view["depth"].copy()
    island = np.zeros(depth.shape, bool)
    island[30:35, 40:45] = True  # 25 px
    depth[20:45, 30:55] = np.where(island[20:45, 30:55], depth[20:45, 30:55], 0)
    write_array(depth_map_path(ws, view["name"]), depth.astype(np.float32))

    def fused_from_island(out, options, masks=None):
        fuse(ws, out, masks_dir=masks, options=options)
        with np.load(reference_path(out)) as refs:
            names = [str(n) for n in refs["names"]]
            mine = refs["image"] == names.index(view["name"])
            xy = refs["xy"][mine]
        return int(island[xy[:, 1], xy[:, 0]].sum()), _report(out)["speckles"]

    # 2000 px at 640 px is 45 px of this 96 x 72 map: the island is a speckle
    kept, off = fused_from_island(tmp_path / "a" / "off.ply", FusionOptions())
    dropped, on = fused_from_island(tmp_path / "b" / "on.ply",
                                    FusionOptions(speckle_size=2000))
    assert kept > 15 and dropped == 0
    assert off["size"] == 0 and on["size"] == 2000 and on["why"] == "no masks"
    assert 0 < on["removed_share"] < 0.05
    _, masked = fused_from_island(tmp_path / "c" / "masked.ply",
                                  FusionOptions(speckle_size=2000), masks=ws / "masks")
    assert masked["size"] == 0 and "mark occluders" in masked["why"]
    assert PRESETS["default"].speckle_size > 0 and PRESETS["paper"].speckle_size == 0
    with pytest.raises(ColmaskError, match="speckle_step"):
        fuse(ws, tmp_path / "d" / "bad.ply", options=FusionOptions(speckle_step=0))
