"""External MVS backends: colmap (pycolmap, CUDA), apd-mvs, openmvs.

APD-MVS (CUDA only) and OpenMVS (no package; users build it) are not available on
CI, so their run paths are exercised end to end with STAND-IN executables
(tests/fakes/fake_apd.py, fake_openmvs.py) that read and write the real
binaries' file formats but only "reconstruct" the known ground plane. What
these tests prove: colmask's conversion into each binary's input layout, its
command line, the collection and conversion of its outputs, and the masking;
not that the real binaries accept them. For OpenMVS that is
tests/test_openmvs_binaries.py, run where $COLMASK_OPENMVS_BIN names a build.
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from fakes import stand_in
from fakes.scenes import build_plane_workspace, in_rect, plane_depth
from test_depth_filters import read_ply_xyz

from colmask import plugins
from colmask.dense.external.apd_mvs import ApdMvsBackend
from colmask.dense.external.colmap_pm import ColmapPatchMatchBackend
from colmask.dense.external.openmvs import OpenMVSBackend
from colmask.errors import ColmaskError
from colmask.io import apd as apd_io
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array
from colmask.io.mask_files import colmap_mask_name, read_mask
from colmask.io.openmvs import read_dmap


@pytest.fixture
def scene(tmp_path):
    return build_plane_workspace(tmp_path, write_maps=False)


def test_registered():
    assert {"colmap", "apd-mvs", "openmvs"} <= set(plugins.names("mvs_backend"))


def test_backends_take_the_common_dense_options():
    # colmask.dense.run passes these to every backend
    common = {"preset": "paper", "device": "cpu", "overwrite": False}
    for cls in (ApdMvsBackend, OpenMVSBackend, ColmapPatchMatchBackend):
        cls(**common)
    with pytest.raises(TypeError, match="apd-mvs"):
        ApdMvsBackend(**common, window=3)


def _check_maps(scene, masked: bool = True) -> None:
    for name, pose in zip(scene.names, scene.cam_from_world, strict=True):
        depth = read_array(depth_map_path(scene.workspace, name))
        normal = read_array(normal_map_path(scene.workspace, name))
        true_depth, true_normal = plane_depth(scene.K, pose, scene.size)
        valid = read_mask(scene.masks / colmap_mask_name(name)) if masked else depth > 0
        assert np.allclose(depth[valid], true_depth[valid], rtol=1e-5)
        assert np.allclose(normal[valid], true_normal[valid], atol=1e-5)
        assert (true_normal[..., 2] < 0).all()  # the plane faces the cameras
        if masked:
            assert (~valid).any() and (depth[~valid] == 0).all() and (normal[~valid] == 0).all()


# --- colmap ----------------------------------------------------------------------------------


def test_colmap_backend_needs_cuda_pycolmap(scene):
    import pycolmap

    if pycolmap.has_cuda:
        pytest.skip("this pycolmap has CUDA")
    with pytest.raises(ColmaskError, match="needs pycolmap built with CUDA.*filter-depth"):
        ColmapPatchMatchBackend().run(scene.workspace, scene.masks)


@pytest.mark.gpu
@pytest.mark.slow
def test_colmap_backend_on_cuda(tmp_path):
    import pycolmap

    if not pycolmap.has_cuda:
        pytest.skip("needs pycolmap with CUDA")
    scene = build_plane_workspace(tmp_path, write_maps=False, size=(160, 120))
    stereo = ColmapPatchMatchBackend(max_image_size=160).run(scene.workspace, scene.masks)
    for name in scene.names:
        depth = read_array(stereo / "depth_maps" / f"{name}.geometric.bin")
        assert (depth[~read_mask(scene.masks / colmap_mask_name(name))] == 0).all()


# --- apd-mvs, with the stand-in binary -------------------------------------------------------


def test_apd_input_layout(scene, tmp_path):
    from colmask.dense.external.apd_mvs import export_apd_input

    apd = export_apd_input(scene.workspace, tmp_path / "apd")
    folder = tmp_path / "apd"
    assert sorted(p.name for p in (folder / "images").iterdir()) == [
        f"{i:08d}.jpg" for i in range(3)]
    assert (folder / "names.txt").read_text().split() == scene.names == apd.names
    pairs = apd_io.read_pairs(folder / "pair.txt")
    assert set(pairs) == {0, 1, 2}
    assert all(len(s) == 2 and all(score == 60 for _, score in s) for s in pairs.values())
    cam = apd_io.read_camera(folder / "cams" / "00000001_cam.txt")
    assert np.allclose(cam.cam_from_world[:3], scene.cam_from_world[1])
    assert np.allclose(cam.K, scene.K)
    assert cam.depth_min == pytest.approx(6.0 * 0.75) and cam.depth_max == pytest.approx(7.5)


def test_apd_backend_end_to_end_with_stand_in(scene, tmp_path):
    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    stereo = ApdMvsBackend(apd_binary=str(fake)).run(scene.workspace, scene.masks)
    apd_out = scene.workspace / "apd" / "APD"
    # the stand-in deleted its maps after fusing, as APD does: colmask collected them first
    assert (apd_out / "APD.ply").is_file()
    assert not list(apd_out.rglob("*.dmb")) and not list(apd_out.rglob("*.bin"))
    # APD's own fusion got the masks as blocks/mask_<i>.jpg
    apd_cloud = read_ply_xyz(apd_out / "APD.ply")
    assert len(apd_cloud) > 100 and not in_rect(apd_cloud, scene.masked_rect, 0.25).any()
    _check_maps(scene)  # right cameras (depths match the plane) and world -> camera normals
    assert (stereo / "fusion.cfg").read_text().split() == scene.names
    assert (scene.workspace / "apd" / "colmask-done").is_file()


def test_mvs_command_configures_apd_through_option_and_records_its_report(scene, tmp_path):
    from colmask.cli import main
    from colmask.io.binary import read_json

    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    assert main(["mvs", str(scene.workspace), "--masks", str(scene.masks), "--backend",
                 "apd-mvs", "--option", f"apd_binary={fake}", "--option", "max_sources=1"]) == 0
    _check_maps(scene)
    report = read_json(scene.workspace / "mvs_report.json", "report")
    assert report["backend"] == "apd-mvs" and report["binary"] == str(fake)
    assert report["images"] == len(scene.names) and report["reused"] is False
    assert report["masking"]["depths_zeroed"] > 0  # the backend's report(), as filter-depth's
    pairs = apd_io.read_pairs(scene.workspace / "apd" / "pair.txt")
    assert all(len(sources) == 1 for sources in pairs.values())  # max_sources reached APD


def test_apd_backend_rerun_skips_and_env_var(scene, tmp_path, monkeypatch):
    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    monkeypatch.setenv("COLMASK_APD_MVS", str(fake))
    ApdMvsBackend().run(scene.workspace, None)
    _check_maps(scene, masked=False)
    monkeypatch.setenv("FAKE_APD_EXIT", "3")  # would fail if it ran again
    ApdMvsBackend().run(scene.workspace, scene.masks)
    _check_maps(scene)
    with pytest.raises(ColmaskError, match="exit code 3"):
        ApdMvsBackend(overwrite=True).run(scene.workspace, scene.masks)


def test_apd_binary_missing(scene, tmp_path, monkeypatch):
    monkeypatch.delenv("COLMASK_APD_MVS", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(ColmaskError, match="'APD' not found on PATH.*COLMASK_APD_MVS"):
        ApdMvsBackend().run(scene.workspace, scene.masks)
    with pytest.raises(ColmaskError, match="APD-MVS binary not found: /nope/APD"):
        ApdMvsBackend(apd_binary="/nope/APD").run(scene.workspace, scene.masks)


def test_apd_binary_fails_with_stderr_tail(scene, tmp_path, monkeypatch):
    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    monkeypatch.setenv("FAKE_APD_EXIT", "1")
    with pytest.raises(ColmaskError, match="exit code 1.*no kernel image is available"):
        ApdMvsBackend(apd_binary=str(fake)).run(scene.workspace, scene.masks)


def test_apd_images_of_different_sizes(tmp_path):
    import cv2

    scene = build_plane_workspace(tmp_path, write_maps=False, ext=".jpg")
    cv2.imwrite(str(scene.workspace / "images" / scene.names[1]), np.zeros((10, 10, 3), np.uint8))
    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    with pytest.raises(ColmaskError, match="Images may error"):
        ApdMvsBackend(apd_binary=str(fake)).run(scene.workspace, scene.masks)


def test_apd_maps_deleted_before_collection(scene, tmp_path):
    """A build that prints nothing colmask recognises and deletes its maps: a clear error."""
    script = tmp_path / "quiet_apd.py"
    script.write_text(
        "import sys, subprocess, os\n"
        f"r = subprocess.run([{str(stand_in(tmp_path / 'bin', 'fake_apd.py', 'APD'))!r},"
        " *sys.argv[1:]], capture_output=True)\n"
        "sys.exit(r.returncode)\n"
    )
    quiet = tmp_path / "bin" / "quiet"
    quiet.write_text(f"#!/bin/sh\nexec {sys.executable} {script} \"$@\"\n")
    quiet.chmod(0o755)
    with pytest.raises(ColmaskError, match="left no depth/normal maps for 3 image"):
        ApdMvsBackend(apd_binary=str(quiet)).run(scene.workspace, scene.masks)


def test_apd_corrupt_output(scene, tmp_path):
    script = tmp_path / "bad_apd.sh"
    script.write_text(
        "#!/bin/sh\nfor i in 00000000 00000001 00000002; do mkdir -p \"$1/APD/$i\";"
        " printf 'garbage' > \"$1/APD/$i/depths.dmb\"; cp \"$1/APD/$i/depths.dmb\""
        " \"$1/APD/$i/normals.dmb\"; echo \"Processing image: $i done!\"; done\n"
    )
    script.chmod(0o755)
    with pytest.raises(ColmaskError, match="corrupt APD-MVS map .*depths.dmb"):
        ApdMvsBackend(apd_binary=str(script)).run(scene.workspace, scene.masks)


def test_apd_world_normals_rotated_into_camera_frame(scene, tmp_path):
    """A tilted camera: the camera-frame normal must be R n_world, not n_world."""
    from colmask.dense.external.apd_mvs import ApdInput, convert_apd_outputs

    angle = np.radians(20)
    R = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    R = R @ scene.cam_from_world[0][:, :3]
    pose = np.hstack([R, (-R @ np.array([0, 0, 6.0]))[:, None]])
    src = tmp_path / "maps" / "00000000"
    src.mkdir(parents=True)
    depth, _ = plane_depth(scene.K, pose, scene.size)
    apd_io.write_mat(src / "depths.dmb", depth)
    world = np.broadcast_to(np.array([0, 0, 1], np.float32), (*depth.shape, 3)).copy()
    world[0, 0] = [0, 0, -1]  # a back-facing estimate is flipped to face the camera
    apd_io.write_mat(src / "normals.dmb", world)
    apd = ApdInput(tmp_path, scene.names[:1], [pose], [scene.K], scene.size)
    convert_apd_outputs(apd, [tmp_path / "maps"], scene.workspace)
    normal = read_array(normal_map_path(scene.workspace, scene.names[0]))
    assert np.allclose(normal, R @ [0, 0, 1.0], atol=1e-6)


@pytest.mark.slow
def test_apd_then_stereo_fusion_excludes_masked_footprint(scene, tmp_path):
    """The stand-in's maps through colmask's conversion and mask, fused by pycolmap (real)."""
    import pycolmap

    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    ApdMvsBackend(apd_binary=str(fake)).run(scene.workspace, scene.masks)
    ply = tmp_path / "fused.ply"
    pycolmap.stereo_fusion(ply, scene.workspace, output_type="PLY")
    xyz = read_ply_xyz(ply)
    assert len(xyz) > 100 and not in_rect(xyz, scene.masked_rect, 0.25).any()
    assert np.abs(xyz[:, 2]).max() < 1e-3  # on the plane


@pytest.mark.slow
def test_apd_then_colmask_fusion(scene, tmp_path):
    from colmask.dense import fusion

    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    ApdMvsBackend(apd_binary=str(fake)).run(scene.workspace, scene.masks)
    ply = fusion.fuse(scene.workspace, tmp_path / "fused.ply", masks_dir=scene.masks)
    xyz = read_ply_xyz(ply)
    assert len(xyz) > 100 and not in_rect(xyz, scene.masked_rect, 0.25).any()


# --- openmvs, with the stand-in binaries -----------------------------------------------------


def _openmvs_bin(tmp_path: Path) -> Path:
    folder = tmp_path / "openmvs-bin"
    for tool in ("InterfaceCOLMAP", "DensifyPointCloud"):
        stand_in(folder, "fake_openmvs.py", tool)
    return folder


def test_openmvs_backend_end_to_end_with_stand_in(scene, tmp_path):
    stereo = OpenMVSBackend(openmvs_bin=str(_openmvs_bin(tmp_path))).run(
        scene.workspace, scene.masks)
    work = scene.workspace / "openmvs"
    # colmask asked DensifyPointCloud to keep its dmaps and gave it OpenMVS-named masks
    dmaps = sorted(work.glob("depth*.dmap"))
    assert len(dmaps) == 3 and (work / "scene_dense.ply").is_file()
    for name in scene.names:
        exported = read_mask(work / "masks" / f"{Path(name).stem}.mask.png")
        assert np.array_equal(exported, read_mask(scene.masks / colmap_mask_name(name)))
    assert (read_dmap(dmaps[0]).depth == 0).any()  # the stand-in applied them, as OpenMVS does
    _check_maps(scene)
    assert (stereo / "fusion.cfg").read_text().split() == scene.names


def test_openmvs_backend_half_resolution(scene, tmp_path):
    OpenMVSBackend(openmvs_bin=str(_openmvs_bin(tmp_path)), resolution_level=1).run(
        scene.workspace, scene.masks)
    depth = read_array(depth_map_path(scene.workspace, scene.names[0]))
    assert depth.shape == (24, 32)


def test_openmvs_relative_workspace(scene, tmp_path, monkeypatch):
    # OpenMVS reads relative -i/-o/--image-folder paths from its -w folder (so does the
    # stand-in): colmask must not hand it paths relative to the current folder
    monkeypatch.chdir(scene.workspace.parent)
    OpenMVSBackend(openmvs_bin=str(_openmvs_bin(tmp_path))).run(
        Path(scene.workspace.name), Path(scene.masks.name))
    _check_maps(scene)


def _set_camera(workspace: Path, model: str, params: list[float]) -> None:
    import pycolmap

    rec = pycolmap.Reconstruction(str(workspace / "sparse"))
    cam = rec.cameras[1]
    cam.model = getattr(pycolmap.CameraModelId, model)
    cam.params = params
    rec.write(str(workspace / "sparse"))


def test_openmvs_simple_pinhole_is_written_as_pinhole(scene, tmp_path):
    f, cx, cy = scene.K[0, 0], scene.K[0, 2], scene.K[1, 2]
    _set_camera(scene.workspace, "SIMPLE_PINHOLE", [f, cx, cy])
    OpenMVSBackend(openmvs_bin=str(_openmvs_bin(tmp_path))).run(scene.workspace, scene.masks)
    cameras = (scene.workspace / "openmvs" / "colmap" / "sparse" / "cameras.txt").read_text()
    assert " PINHOLE 64 48 " in cameras
    _check_maps(scene)
    _set_camera(scene.workspace, "SIMPLE_RADIAL", [f, cx, cy, 0.01])
    with pytest.raises(ColmaskError, match="PINHOLE cameras only but camera 1 is SIMPLE_RADIAL"):
        OpenMVSBackend(openmvs_bin=str(_openmvs_bin(tmp_path))).run(scene.workspace)


def test_openmvs_images_in_subfolders_with_one_basename(scene, tmp_path):
    # without masks two images may share a basename; each dmap names its image by path
    import pycolmap

    rec = pycolmap.Reconstruction(str(scene.workspace / "sparse"))
    renamed = {}
    for image, sub in zip(sorted(rec.images.values(), key=lambda i: i.name), "abc", strict=True):
        new = f"{sub}/frame.png"
        (scene.workspace / "images" / sub).mkdir()
        (scene.workspace / "images" / image.name).rename(scene.workspace / "images" / new)
        renamed[image.name] = new
        image.name = new
    rec.write(str(scene.workspace / "sparse"))
    OpenMVSBackend(openmvs_bin=str(_openmvs_bin(tmp_path))).run(scene.workspace)
    for name, pose in zip(scene.names, scene.cam_from_world, strict=True):
        depth = read_array(depth_map_path(scene.workspace, renamed[name]))
        assert np.allclose(depth, plane_depth(scene.K, pose, scene.size)[0], rtol=1e-5)


def test_openmvs_failure_shows_its_error_lines(scene, tmp_path):
    # OpenMVS logs "error: ..." on stdout, between its banner and a memory report
    folder = _openmvs_bin(tmp_path)
    (folder / "DensifyPointCloud").write_text(
        "#!/bin/sh\necho '01:53:07 [App     ] OpenMVS x64 v2.3.0'\n"
        "echo '01:53:07 [App     ] error: invalid project'\n"
        "echo '01:53:07 [App     ] MEMORYINFO: {'\necho '} ENDINFO'\nexit 1\n")
    with pytest.raises(ColmaskError, match=r"exit code 1\).*its errors: error: invalid project$"):
        OpenMVSBackend(openmvs_bin=str(folder)).run(scene.workspace, scene.masks)


def test_openmvs_missing_binary_and_failure(scene, tmp_path, monkeypatch):
    monkeypatch.delenv("COLMASK_OPENMVS_BIN", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(ColmaskError, match="InterfaceCOLMAP.*COLMASK_OPENMVS_BIN"):
        OpenMVSBackend().run(scene.workspace, scene.masks)
    folder = _openmvs_bin(tmp_path)
    (folder / "DensifyPointCloud").write_text("#!/bin/sh\necho 'out of memory' >&2\nexit 9\n")
    with pytest.raises(ColmaskError, match="DensifyPointCloud failed.*exit code 9.*out of memory"):
        OpenMVSBackend(openmvs_bin=str(folder)).run(scene.workspace, scene.masks)


def test_openmvs_corrupt_dmap(scene, tmp_path):
    folder = _openmvs_bin(tmp_path)
    (folder / "DensifyPointCloud").write_text(
        "#!/bin/sh\nprintf 'DR' > \"$3/depth0000.dmap\"\n")
    with pytest.raises(ColmaskError, match="corrupt OpenMVS depth map .*depth0000.dmap"):
        OpenMVSBackend(openmvs_bin=str(folder)).run(scene.workspace, scene.masks)


def test_openmvs_dmap_of_another_image_size(scene, tmp_path):
    folder = _openmvs_bin(tmp_path)
    header = b"DR" + struct.pack("<BBIIIIff", 1, 0, 80, 60, 80, 60, 1, 2)
    name = Path(scene.names[0]).name
    body = struct.pack("<H", len(name)) + name.encode() + struct.pack("<II", 1, 0)
    body += b"\0" * (21 * 8) + b"\0" * (80 * 60 * 4)
    (tmp_path / "dm.bin").write_bytes(header + body)
    (folder / "DensifyPointCloud").write_text(f"#!/bin/sh\ncp {tmp_path / 'dm.bin'} "
                                              "\"$3/depth0000.dmap\"\n")
    with pytest.raises(ColmaskError, match="made for a 80x60 px image but frame_000.png is 64x48"):
        OpenMVSBackend(openmvs_bin=str(folder)).run(scene.workspace, scene.masks)


def test_binary_timeout_kills_a_silent_binary(tmp_path):
    from colmask.dense.external.process import run_binary

    script = tmp_path / "hang.sh"
    script.write_text("#!/bin/sh\nsleep 30\necho never\n")  # a child holds stdout
    script.chmod(0o755)
    with pytest.raises(ColmaskError, match="did not finish within 0.5 s"):
        run_binary([script], "hang", tmp_path / "logs", timeout_s=0.5)


def test_apd_bad_mask_fails_before_the_run(scene, tmp_path, monkeypatch):
    fake = stand_in(tmp_path / "bin", "fake_apd.py", "APD")
    monkeypatch.setenv("FAKE_APD_EXIT", "5")  # a run would fail with exit code 5 instead
    (scene.masks / colmap_mask_name(scene.names[2])).unlink()
    with pytest.raises(ColmaskError, match="mask not found: .*frame_002.png.png"):
        ApdMvsBackend(apd_binary=str(fake)).run(scene.workspace, scene.masks)
