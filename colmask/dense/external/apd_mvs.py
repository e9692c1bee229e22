"""``apd-mvs``: the external APD-MVS binary (whoiszzj/APD-MVS, CUDA only) as an MVS backend.

APD-MVS takes no mask in matching, so colmask can only apply masks to its
outputs (masked depth and normal values are zeroed) and in fusion; for masks in
the matching cost and the deformable support, use the built-in backend.

Steps: the undistorted workspace is converted to APD's input layout under
``WORKSPACE/apd/`` (``images/%08d.jpg``, ``cams/%08d_cam.txt``, ``pair.txt``
with view scores from the sparse model, ``names.txt`` = index -> image name);
``APD WORKSPACE/apd [gpu]`` runs; its depth and normal maps are collected while
it runs, because after fusing it deletes them (hard links made on each
``Processing image: N done!`` line keep the data); the masks also go to
``apd/blocks/mask_<i>.jpg``, which APD's own fusion reads; the maps become
``stereo/depth_maps|normal_maps/<name>.geometric.bin`` (normals rotated from
APD's world frame into the camera frame); APD's own cloud stays in
``apd/APD/APD.ply``. Fusion is then colmask's (``colmask fuse --masks``).
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colmask.dense.depth_filters import check_same_frame, read_validity
from colmask.dense.external.process import ExternalBackend, resolve_binary, run_binary
from colmask.errors import ColmaskError
from colmask.files import write_text
from colmask.interfaces import MVSOptions, option
from colmask.io import apd as apd_io
from colmask.io.depth_maps import depth_map_path, normal_map_path, write_array
from colmask.io.mask_files import colmap_mask_name

ENV = "COLMASK_APD_MVS"
DONE_LINE = re.compile(r"Processing image:\s*(\d+)\s*done")
COLLECTED = ("depths.dmb", "normals.dmb")
DONE = "colmask-done"  # in WORKSPACE/apd once the maps are converted: a rerun skips APD


@dataclass(frozen=True, kw_only=True)
class ApdOptions(MVSOptions):
    """APD-MVS has no parameters to set (its compiled-in values are compared with the
    paper's Table A1 in the notes) and always runs on CUDA: ``preset`` is not used and
    ``device`` only picks the GPU (cuda:N)."""

    device: str = option("cuda", "cuda or cuda:N: the GPU APD runs on")
    depth_range: tuple[float, float] | None = option(
        None, "MIN MAX replacing every image's range from its sparse points", unit="m")
    apd_binary: str | None = option(
        None, f"path to APD (default ${ENV}, then `APD` on PATH)")
    gpu_index: int | None = option(None, "APD's second argument (default: N of cuda:N, else 0)")
    max_sources: int = option(20, "sources per reference in pair.txt (colmap2mvsnet's top 20)")
    timeout_s: float | None = option(None, "wall-clock limit for the APD run (None = none)",
                                     unit="s")


@dataclass
class ApdInput:
    folder: Path
    names: list[str]  # index i -> image name
    cam_from_world: list[np.ndarray]  # [3 x 4] each
    K: list[np.ndarray]  # [3 x 3] px each
    size: tuple[int, int]  # (width, height) px, the same for every image


def export_apd_input(
    workspace: Path, folder: Path, max_sources: int = 20,
    depth_range: tuple[float, float] | None = None,
) -> ApdInput:
    """Write ``images/%08d.jpg``, ``cams/``, ``pair.txt`` and ``names.txt`` under ``folder``.

    ``depth_range`` (m) replaces every image's range from its sparse points.
    """
    from colmask.io.colmap_model import read_model

    sparse = workspace / "sparse"
    rec = read_model(sparse)
    images = sorted(rec.images.values(), key=lambda im: im.name)
    if len(images) < 2:
        raise ColmaskError(f"APD-MVS needs at least 2 images; {sparse} has {len(images)}")
    sizes = {(rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height) for im in images}
    if len(sizes) != 1:
        raise ColmaskError(
            f"APD-MVS needs all images the same size; {sparse} has {sorted(sizes)} px"
        )
    xyz = {int(pid): p.xyz for pid, p in rec.points3D.items()}
    names, poses, centers, point_ids, cams, Ks = [], [], [], [], [], []
    for i, im in enumerate(images):
        camera = rec.cameras[im.camera_id]
        if camera.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise ColmaskError(
                f"APD-MVS needs an undistorted workspace (PINHOLE cameras); {im.name} uses "
                f"{camera.model.name}"
            )
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        cam_from_world = np.asarray(pose.matrix(), float)  # [3 x 4]
        ids = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], np.int64)
        if len(ids) == 0:
            raise ColmaskError(
                f"image {im.name} observes no sparse points: APD-MVS needs its depth range"
            )
        pts = np.array([xyz[int(p)] for p in ids])
        z = (pts @ cam_from_world[:, :3].T + cam_from_world[:, 3])[:, 2]
        dmin, dmax = apd_io.depth_range(z) if depth_range is None else depth_range
        if not 0 < dmin < dmax:
            raise ColmaskError(f"image {im.name}: no sparse points in front of the camera")
        extrinsic = np.vstack([cam_from_world, [0, 0, 0, 1]])
        cams.append(apd_io.ApdCamera(extrinsic, camera.calibration_matrix(), dmin, dmax,
                                     (dmax - dmin) / 191.0, 192.0))
        names.append(im.name)
        Ks.append(camera.calibration_matrix())
        poses.append(cam_from_world)
        centers.append(-cam_from_world[:, :3].T @ cam_from_world[:, 3])
        point_ids.append(ids)
        _write_jpg(workspace / "images" / im.name, folder / "images" / f"{i:08d}.jpg")
    apd_io.write_cameras(folder / "cams", cams)
    scores = apd_io.view_scores(np.array(centers), point_ids, xyz)
    write_text(folder / "pair.txt", apd_io.format_pairs(apd_io.select_sources(scores, max_sources)))
    write_text(folder / "names.txt", "".join(f"{n}\n" for n in names))
    return ApdInput(folder, names, poses, Ks, sizes.pop())


def _write_jpg(src: Path, dst: Path) -> None:
    """JPEG as APD requires; a .jpg is linked or copied unchanged, anything else re-encoded."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.unlink(missing_ok=True)
    if not src.is_file():
        raise ColmaskError(f"image not found: {src}")
    if src.suffix.lower() in (".jpg", ".jpeg"):
        try:
            os.link(src, dst)
        except OSError:
            shutil.copyfile(src, dst)
        return
    image = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if image is None:
        raise ColmaskError(f"cannot decode image {src}")
    if not cv2.imwrite(str(dst), image, [cv2.IMWRITE_JPEG_QUALITY, 98]):
        raise ColmaskError(f"could not encode {dst}")


def write_fusion_blocks(apd: ApdInput, masks_dir: Path) -> None:
    """``blocks/mask_<i>.jpg``: APD's only mask input, read by its own fusion (< 128 skipped).

    It affects APD's ``APD.ply`` only (reference pixels); colmask's maps are masked anyway.
    JPEG at quality 100 keeps 0/255 masks well clear of the 128 threshold.
    """
    for i, name in enumerate(apd.names):
        valid = read_validity(masks_dir / colmap_mask_name(name), apd.size)
        path = apd.folder / "blocks" / f"mask_{i}.jpg"  # APD does not zero-pad this id
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), np.where(valid, 255, 0).astype(np.uint8),
                           [cv2.IMWRITE_JPEG_QUALITY, 100]):
            raise ColmaskError(f"could not encode {path}")


class _Collector:
    """Hard-links APD's maps of image N into ``keep/`` whenever APD reports N done.

    APD rewrites ``depths.dmb`` in place on every pass and deletes it after
    fusion; the link keeps the inode alive. Re-linking when the inode changed
    also covers builds that write a new file per pass.
    """

    def __init__(self, apd_out: Path, keep: Path) -> None:
        self.apd_out, self.keep = apd_out, keep

    def __call__(self, line: str) -> None:
        match = DONE_LINE.search(line)
        if match is None:
            return
        index = int(match.group(1))
        for fname in COLLECTED:
            src = self.apd_out / f"{index:08d}" / fname
            dst = self.keep / f"{index:08d}" / fname
            if not src.is_file():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            if dst.exists() and os.path.samestat(dst.stat(), src.stat()):
                continue
            dst.unlink(missing_ok=True)
            try:
                os.link(src, dst)
            except OSError:  # no hard links here: a copy of the current version
                shutil.copyfile(src, dst)


def convert_apd_outputs(apd: ApdInput, sources: list[Path], workspace: Path) -> int:
    """``<source>/%08d/{depths,normals}.dmb`` -> COLMAP geometric maps; returns images converted.

    The first of ``sources`` that holds an image's maps wins. APD's normals are in
    the world frame: ``n_cam = R n_world``, flipped where needed to face the camera
    (COLMAP's convention), and zero where the depth is 0.
    """
    w, h = apd.size
    missing = []
    for i, name in enumerate(apd.names):
        found = [s / f"{i:08d}" for s in sources if (s / f"{i:08d}" / "depths.dmb").is_file()]
        if not found or not (found[0] / "normals.dmb").is_file():
            missing.append(name)
            continue
        depth_file, normal_file = found[0] / "depths.dmb", found[0] / "normals.dmb"
        depth = apd_io.read_mat(depth_file)
        normal_world = apd_io.read_mat(normal_file)
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise ColmaskError(f"{depth_file} is not a float32 single-channel map")
        if normal_world.shape != (*depth.shape, 3) or normal_world.dtype != np.float32:
            raise ColmaskError(
                f"{normal_file} is {normal_world.shape} but its depth map is {depth.shape} "
                "(expected float32, 3 channels, same size)"
            )
        check_same_frame((depth.shape[1], depth.shape[0]), (w, h), f"APD depth map {depth_file}")
        hd, wd = depth.shape
        K = apd.K[i].copy()
        K[:2] *= np.array([[wd / w], [hd / h]])  # maps smaller than the image: scaled camera
        xs, ys = np.meshgrid(np.arange(wd, dtype=float), np.arange(hd, dtype=float))
        rays = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1) @ np.linalg.inv(K).T
        normal = normal_world.reshape(-1, 3).astype(np.float64) @ apd.cam_from_world[i][:, :3].T
        normal[np.sum(normal * rays, 1) > 0] *= -1  # face the camera
        normal = normal.reshape(hd, wd, 3).astype(np.float32)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        normal[depth == 0] = 0
        write_array(depth_map_path(workspace, name), depth)
        write_array(normal_map_path(workspace, name), normal)
    if missing:
        shown = ", ".join(missing[:5])
        raise ColmaskError(
            f"APD-MVS left no depth/normal maps for {len(missing)} image(s) ({shown}); it deletes "
            f"them after fusion and colmask could not collect them (see the logs in {apd.folder})"
        )
    return len(apd.names)


class ApdMvsBackend(ExternalBackend):
    """External APD-MVS; masks apply to its outputs and to fusion only (see module docstring)."""

    name = "apd-mvs"
    description = "external APD-MVS binary (CUDA); masks on outputs and fusion only"

    Options = ApdOptions

    @property
    def gpu_index(self) -> int:
        o = self.options
        if o.gpu_index is not None:
            return o.gpu_index
        return int(o.device.partition(":")[2] or 0)

    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path:
        workspace = Path(workspace)
        binary = resolve_binary(self.options.apd_binary, ENV, "APD", "APD-MVS")
        folder = workspace / "apd"
        stereo = workspace / "stereo"
        if (folder / DONE).is_file() and not self.options.overwrite:
            return self.finish(workspace, masks_dir, binary, reused=True)
        if folder.exists():  # start clean so that stale maps cannot leak in
            shutil.rmtree(folder)
        apd = export_apd_input(workspace, folder, self.options.max_sources,
                                 self.options.depth_range)
        if masks_dir is not None:  # checked now, before the long run
            write_fusion_blocks(apd, Path(masks_dir))
        keep = folder / "collected"
        run_binary(
            [binary, folder, str(self.gpu_index)], "APD-MVS", folder,
            on_line=_Collector(folder / "APD", keep), timeout_s=self.options.timeout_s,
        )
        # the collected links first; builds that keep their maps leave them in APD/
        convert_apd_outputs(apd, [keep, folder / "APD"], workspace)
        write_text(stereo / "fusion.cfg", "".join(f"{n}\n" for n in apd.names))
        shutil.rmtree(keep, ignore_errors=True)  # the maps live on in stereo/
        write_text(folder / DONE, f"APD-MVS {binary}\n")
        return self.finish(workspace, masks_dir, binary)
