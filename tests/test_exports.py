"""``colmask export-masks``: every format read back by that tool's own documented rule.

Each reader below implements the rule as the tool documents or codes it (docs/formats.md
cites the source), independently of colmask.io.exports, and must give back the source masks.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.files import write_json
from colmask.io.exports import FORMATS, downscale_valid, export
from colmask.io.mask_files import CAMERA_MASK, write_mask

W, H = 40, 30
NAMES = ("a.png", "b.jpg", "sub/c.png")


def _valid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    valid = np.ones((H, W), bool)
    valid[:2] = valid[-2:] = False  # the border
    y, x = rng.integers(3, H - 10), rng.integers(3, W - 12)
    valid[y : y + 7, x : x + 9] = False  # an occluder
    valid[rng.integers(3, H - 3), 5:30] = False  # a one-pixel line, for the downscaling
    return valid


@pytest.fixture
def scene(tmp_path):
    images, masks = tmp_path / "images", tmp_path / "masks"
    truth = {}
    for i, name in enumerate(NAMES):
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        rgb = np.random.default_rng(i).integers(0, 255, (H, W, 3), np.uint8)
        cv2.imwrite(str(images / name), rgb)
        truth[name] = _valid(i)
        write_mask(masks / f"{name}.png", truth[name])
    border = np.ones((H, W), bool)
    border[:2] = border[-2:] = False
    write_mask(masks / CAMERA_MASK, border)
    write_json(masks / "masks_report.json", {"format": "colmap"})
    return images, masks, truth


def _gray(path: Path) -> np.ndarray:
    array = np.array(Image.open(path))
    assert array.ndim == 2, f"{path} is not single-channel"
    return array


# --- readers, one per tool, from its documentation or source -----------------------------


def read_colmap(out, images, names):
    # COLMAP: mask_path/<image name>.png, subfolders kept; 0 pixels are ignored
    return {n: _gray(out / f"{n}.png") != 0 for n in names}


def read_openmvs(out, images, names):
    # DensifyPointCloud: mask-path + Util::getFileName(name) + ".mask.png"; label 0 ignored
    return {n: _gray(out / (os.path.splitext(os.path.basename(n))[0] + ".mask.png")) != 0
            for n in names}


def read_odm(out, images, names):
    # ODM stages/dataset.py: one folder; files whose stem ends in _mask are masks, looked up as
    # "<image stem>_mask"; OpenSfM ignores black (0) mask pixels
    entries = os.listdir(out)
    exts = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp"}
    photos = [f for f in entries if os.path.splitext(f)[1].lower() in exts
              and not os.path.splitext(f)[0].endswith("_mask")]
    found = {os.path.splitext(f)[0]: f for f in entries
             if os.path.splitext(f)[0].endswith("_mask")}
    result = {}
    for n in names:
        base = os.path.basename(n)
        assert base in photos, f"ODM would not find image {base}"
        assert (out / base).read_bytes() == (images / n).read_bytes()
        result[n] = _gray(out / found[os.path.splitext(base)[0] + "_mask"]) > 0
    return result


def read_instant_ngp(out, images, names):
    # nerf_loader.cu: path.parent_path() / "dynamic_mask_{basename}.png" (basename = file name
    # without its extension); a pixel is masked if any of R, G, B is non-zero
    result = {}
    for n in names:
        p = Path(n)
        rgba = np.array(Image.open(out / p.parent / f"dynamic_mask_{p.stem}.png").convert("RGBA"))
        result[n] = ~(rgba[..., :3] != 0).any(axis=2)
    return result


def read_gsplat_alpha(out, images, names):
    # 3DGS: images/<basename of the model's name> opened with PIL; 4 channels -> alpha_mask,
    # and the loss sees render * alpha against the RGB
    result = {}
    for n in names:
        rgba = np.array(Image.open(out / os.path.basename(n)))
        assert rgba.shape == (H, W, 4)
        valid = rgba[..., 3] > 0
        original = np.array(Image.open(images / n).convert("RGB"))
        assert (rgba[..., :3][valid] == original[valid]).all()
        assert (rgba[..., :3][~valid] == 0).all()
        result[n] = valid
    return result


def read_metashape(out, images, names):
    # Import Masks, method From File, template {filename}_mask.png: filename without extension;
    # black = masked
    return {n: _gray(out / f"{os.path.splitext(os.path.basename(n))[0]}_mask.png") > 0
            for n in names}


def read_realitycapture(out, images, names):
    # Image layers: the full image name plus .mask.png, beside the image; black = masked
    return {n: _gray(out / f"{n}.mask.png") > 0 for n in names}


def read_meshroom(out, images, names):
    # PrepareDenseScene tryLoadMask: masksFolder / filename(srcImage).replace_extension("png");
    # masked = (mask(pix) == 0)
    return {n: _gray(out / Path(os.path.basename(n)).with_suffix(".png")) != 0 for n in names}


READERS = {
    "colmap": read_colmap, "openmvs": read_openmvs, "odm": read_odm,
    "instant-ngp": read_instant_ngp, "gsplat-alpha": read_gsplat_alpha,
    "metashape": read_metashape, "realitycapture": read_realitycapture,
    "meshroom": read_meshroom,
}


def test_every_format_has_a_reader():
    assert set(READERS) | {"nerfstudio"} == set(FORMATS)


@pytest.mark.parametrize("fmt", sorted(READERS))
def test_round_trip(scene, tmp_path, fmt):
    images, masks, truth = scene
    out = export(masks, images, tmp_path / "out", fmt=fmt)
    back = READERS[fmt](out, images, NAMES)
    for name in NAMES:
        assert (back[name] == truth[name]).all(), f"{fmt}: {name} differs"
    assert json.loads((out / "export_report.json").read_text())["format"] == fmt


def _nerfstudio_data(tmp_path, images):
    data = tmp_path / "ns"
    frames = []
    for i, n in enumerate(NAMES):
        pose = np.eye(4)
        pose[:3, 3] = (i, 0.5 * i, 1.0)
        frames.append({"file_path": f"images/{os.path.basename(n)}",
                       "transform_matrix": pose.tolist()})
    write_json(data / "transforms.json", {
        "camera_model": "OPENCV", "fl_x": 30.0, "fl_y": 30.0, "cx": W / 2, "cy": H / 2,
        "w": W, "h": H, "frames": frames,
    })
    return data


def _kept_under(valid, shape):
    """Output pixel (i, j) of ``shape`` covers source rows [i H/h, (i+1) H/h) and columns
    likewise, over the whole image (as ffmpeg's scale=iw/k:ih/k maps images_k)."""
    h, w = shape
    out = np.zeros(shape, bool)
    for i in range(h):
        r0, r1 = (i * H) // h, -((-(i + 1) * H) // h)
        for j in range(w):
            c0, c1 = (j * W) // w, -((-(j + 1) * W) // w)
            out[i, j] = valid[r0:r1, c0:c1].all()
    return out


def test_round_trip_nerfstudio(scene, tmp_path):
    images, masks, truth = scene
    data = _nerfstudio_data(tmp_path, images)
    original = (data / "transforms.json").read_bytes()
    export(masks, images, data, fmt="nerfstudio")

    assert (data / "transforms.json.bak").read_bytes() == original
    frames = json.loads((data / "transforms.json").read_text())["frames"]
    for frame, name in zip(frames, NAMES, strict=True):
        # nerfstudio_dataparser: data_dir / mask_path; masks_<k>/<name of mask_path> when
        # downscaled; get_image_mask_tensor_from_path: one channel, .bool() = non-zero kept
        mask_path = Path(frame["mask_path"])
        assert not mask_path.is_absolute()
        assert ((_gray(data / mask_path) != 0) == truth[name]).all()
        for k in (2, 4, 8):
            small = _gray(data / f"masks_{k}" / mask_path.name) != 0
            assert small.shape == (H // k, W // k)
            # masked wins: a pixel is kept iff every source pixel it overlaps is kept
            kept = _kept_under(truth[name], small.shape)
            assert (small == kept).all(), f"masks_{k}/{mask_path.name}"

    # a rerun is refused, --overwrite replaces the masks and keeps the first backup
    with pytest.raises(ColmaskError, match="already exists"):
        export(masks, images, data, fmt="nerfstudio")
    export(masks, images, data, fmt="nerfstudio", overwrite=True)
    assert (data / "transforms.json.bak").read_bytes() == original


def test_nerfstudio_dataparser_if_installed(scene, tmp_path):
    """nerfstudio's own parser, where it is importable (not a colmask dependency)."""
    parser_module = pytest.importorskip("nerfstudio.data.dataparsers.nerfstudio_dataparser")
    images, masks, truth = scene
    data = _nerfstudio_data(tmp_path, images)
    for n in NAMES:
        (data / "images").mkdir(parents=True, exist_ok=True)
        (data / "images" / os.path.basename(n)).write_bytes((images / n).read_bytes())
    export(masks, images, data, fmt="nerfstudio")
    from nerfstudio.data.utils.data_utils import get_image_mask_tensor_from_path

    by_stem = {Path(n).stem: n for n in NAMES}
    for factor in (1, 2):
        config = parser_module.NerfstudioDataParserConfig(
            data=data, downscale_factor=factor, train_split_fraction=1.0
        )
        outputs = config.setup()._generate_dataparser_outputs("train")
        assert len(outputs.mask_filenames) == len(NAMES)
        for path in outputs.mask_filenames:
            mask = get_image_mask_tensor_from_path(path).numpy()[..., 0]
            truth_at = truth[by_stem[path.stem]]
            if factor > 1:
                truth_at = _kept_under(truth_at, (H // factor, W // factor))
            assert (mask == truth_at).all(), str(path)


def test_nerfstudio_masks_take_the_size_of_its_downscaled_images(scene, tmp_path):
    images, masks, _ = scene
    data = _nerfstudio_data(tmp_path, images)
    (data / "images_2").mkdir()
    cv2.imwrite(str(data / "images_2" / "a.png"), np.zeros((16, 21, 3), np.uint8))  # rounded up
    export(masks, images, data, fmt="nerfstudio")
    assert _gray(data / "masks_2" / "a.png").shape == (16, 21)
    assert _gray(data / "masks_2" / "b.png").shape == (H // 2, W // 2)


def test_downscale_keeps_a_thin_occluder():
    valid = np.ones((8, 8), bool)
    valid[3, :] = False
    assert not downscale_valid(valid, (4, 4))[1].any()


def test_refusals(scene, tmp_path):
    images, masks, _ = scene
    with pytest.raises(ColmaskError, match="known: colmap, openmvs, odm"):
        export(masks, images, tmp_path / "o", fmt="colmop")
    with pytest.raises(ColmaskError, match="transforms.json"):
        export(masks, images, tmp_path / "ns", fmt="nerfstudio")
    out = export(masks, images, tmp_path / "o", fmt="meshroom")
    with pytest.raises(ColmaskError, match="--overwrite"):
        export(masks, images, out, fmt="meshroom")
    export(masks, images, out, fmt="meshroom", overwrite=True)


def test_a_mask_without_its_image_is_refused(scene, tmp_path):
    images, masks, truth = scene
    write_mask(masks / "stray.jpg.png", truth["a.png"])
    with pytest.raises(ColmaskError, match="stray.jpg.png"):
        export(masks, images, tmp_path / "o", fmt="odm")
    assert not (tmp_path / "o").exists()


def test_a_mask_of_another_size_is_refused(scene, tmp_path):
    images, masks, _ = scene
    write_mask(masks / "b.jpg.png", np.ones((H + 1, W), bool))
    with pytest.raises(ColmaskError, match=f"{W}x{H + 1} but its image is {W}x{H}"):
        export(masks, images, tmp_path / "o", fmt="metashape")


def test_cli_one_line_errors(scene, tmp_path, capsys):
    images, masks, _ = scene
    argv = ["export-masks", str(masks), "--images", str(images), "-o", str(tmp_path / "o")]
    assert main([*argv, "--format", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "known: colmap" in err
    assert main([*argv, "--format", "instant-ngp"]) == 0
    assert (tmp_path / "o" / "sub" / "dynamic_mask_c.png").is_file()


def test_masks_command_writes_an_export_beside(flat_images, tmp_path):
    out = tmp_path / "masks"
    assert main(["masks", str(flat_images), "-o", str(out), "--segmenter", "none",
                 "--format", "metashape"]) == 0
    assert (out / "f0.png.png").is_file()  # MASKS itself in COLMAP naming, as by default
    assert (tmp_path / "masks-metashape" / "f0_mask.png").is_file()


def test_exported_colmap_masks_drive_pycolmap(tmp_path):
    """End to end: pycolmap's feature extractor, given the export as mask_path, puts no
    keypoint on a masked pixel (the control without masks has keypoints there)."""
    pycolmap = pytest.importorskip("pycolmap")
    from test_colmap_interop import HOLE, _keypoints_by_name, _texture

    images, masks = tmp_path / "images", tmp_path / "masks"
    for i, name in enumerate(("x0.jpg", "sub/x1.jpg")):
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(images / name), _texture(i))
        valid = np.ones(_texture(i).shape[:2], bool)
        valid[HOLE] = False
        write_mask(masks / f"{name}.png", valid)
    out = export(masks, images, tmp_path / "export", fmt="colmap")

    def extract(db, mask_path=None):
        reader = pycolmap.ImageReaderOptions()
        if mask_path is not None:
            reader.mask_path = str(mask_path)
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, device=pycolmap.Device.cpu)
        return _keypoints_by_name(db)

    def in_hole(keypoints):
        rows, cols = HOLE
        return sum(int(((xy[:, 1].astype(int) >= rows.start) & (xy[:, 1].astype(int) < rows.stop)
                        & (xy[:, 0].astype(int) >= cols.start)
                        & (xy[:, 0].astype(int) < cols.stop)).sum())
                   for xy in keypoints.values())

    masked = extract(tmp_path / "masked.db", out)
    assert len(masked) == 2 and all(len(xy) > 50 for xy in masked.values())
    assert in_hole(masked) == 0
    assert in_hole(extract(tmp_path / "plain.db")) > 20
