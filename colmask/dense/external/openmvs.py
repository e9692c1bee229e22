"""``openmvs``: OpenMVS's ``InterfaceCOLMAP`` + ``DensifyPointCloud`` with colmask's masks.

Unlike COLMAP and APD-MVS, DensifyPointCloud takes masks in matching
(``--mask-path DIR --ignore-mask-label 0``: masked pixels start with depth, normal and
confidence 0 and are not estimated; v2.3.0 still leaves depth on a few of them, hence
step 5). Steps, under ``WORKSPACE/openmvs/``:

1. ``colmap/``: the sparse model as text (SIMPLE_PINHOLE cameras written as PINHOLE,
   the only model InterfaceCOLMAP reads) and a link to the images, so that
   InterfaceCOLMAP never sees (and converts) depth maps already in the workspace;
2. ``InterfaceCOLMAP -i colmap -o scene.mvs --image-folder colmap/images``;
3. ``masks/<basename>.mask.png`` from colmask's masks (undistorted, image size);
4. ``DensifyPointCloud scene.mvs --resolution-level 0 --remove-dmaps 0
   [--mask-path masks --ignore-mask-label 0]``;
5. every ``depth%04u.dmap`` (z-depth, camera-frame normals) becomes
   ``stereo/depth_maps|normal_maps/<name>.geometric.bin``, masked once more with
   colmask's own nearest-neighbour rule. OpenMVS's cloud stays in ``scene_dense.ply``.

Every path given to the binaries is absolute and they run in ``openmvs/``: OpenMVS
resolves relative paths against its ``-w`` folder, and writes its own
``<App>-<time>.log`` into the working folder.

Checked against OpenMVS v2.3.0 (docs/external-backends.md): its dmaps store the size
of the *depth map* as the image size, with K at that size (pixel centres at integer
coordinates, so cx, cy are COLMAP's minus 0.5 px); depth%04u counts images in the
order of the scene; normals point towards the camera.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from colmask.dense.depth_filters import (
    check_same_frame,
    image_sizes,
    read_validity,
)
from colmask.dense.external.process import ExternalBackend, resolve_binary, run_binary
from colmask.errors import ColmaskError
from colmask.files import write_text
from colmask.interfaces import MVSOptions, option
from colmask.io.depth_maps import depth_map_path, normal_map_path, write_array
from colmask.io.mask_files import (
    OPENMVS_IGNORE_LABEL,
    check_openmvs_names,
    colmap_mask_name,
    openmvs_mask_name,
    write_mask,
)
from colmask.io.openmvs import list_dmaps, read_dmap

ENV = "COLMASK_OPENMVS_BIN"


@dataclass(frozen=True, kw_only=True)
class OpenMVSOptions(MVSOptions):
    """DensifyPointCloud picks its own depth range and device; its parameters go through
    ``extra_args``, so the common ``preset`` and ``device`` are not used."""

    device: str = option("cuda", "not used: DensifyPointCloud picks its device")
    openmvs_bin: str | None = option(
        None, f"folder of InterfaceCOLMAP and DensifyPointCloud (default ${ENV}, then PATH)")
    resolution_level: int = option(
        0, "DensifyPointCloud --resolution-level (0 = full size; its own default is 1)")
    extra_args: tuple[str, ...] = option(
        (), "appended to DensifyPointCloud's command line, e.g. \"--number-views 8\"")
    timeout_s: float | None = option(None, "per binary (None = no limit)", unit="s")

    def __post_init__(self) -> None:
        if isinstance(self.extra_args, str):  # OpenMVSBackend(extra_args="--a 1") from Python
            object.__setattr__(self, "extra_args", tuple(self.extra_args.split()))


def _binary(options: OpenMVSOptions, name: str) -> Path:
    folder = options.openmvs_bin or os.environ.get(ENV)
    given = str(Path(folder) / name) if folder else None
    return resolve_binary(given, ENV, name, f"OpenMVS {name}")


def export_masks(workspace: Path, masks_dir: Path, out: Path, names: list[str]) -> None:
    """COLMAP-named validity masks -> ``out/<basename>.mask.png`` (0 = ignore)."""
    check_openmvs_names(names)
    sizes = image_sizes(workspace)
    for name in names:
        path = masks_dir / colmap_mask_name(name)
        if not path.is_file():
            raise ColmaskError(f"mask not found: {path} (DensifyPointCloud needs one per image)")
        write_mask(out / openmvs_mask_name(name), read_validity(path, sizes[name]))


def to_pinhole(rec) -> None:
    """InterfaceCOLMAP skips every camera but PINHOLE: SIMPLE_PINHOLE is rewritten as
    PINHOLE (lossless, in ``rec``), any other model is refused."""
    import pycolmap

    for cam in rec.cameras.values():
        if cam.model.name == "SIMPLE_PINHOLE":
            f, cx, cy = cam.params
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.params = [f, f, cx, cy]
        elif cam.model.name != "PINHOLE":
            raise ColmaskError(
                f"OpenMVS InterfaceCOLMAP reads PINHOLE cameras only but camera {cam.camera_id} "
                f"is {cam.model.name}: give it an undistorted workspace (colmask sfm, "
                "colmap image_undistorter)")


def _image_of(image_path: str, names: list[str]) -> str | None:
    """The workspace image a dmap names: its path relative to the dmap folder is
    ``colmap/images/<name>``; a basename alone is accepted where it is unique."""
    parts = PurePosixPath(image_path.replace("\\", "/")).parts
    if parts[:2] == ("colmap", "images") and "/".join(parts[2:]) in names:
        return "/".join(parts[2:])
    matches = [n for n in names if PurePosixPath(n).name == parts[-1]] if parts else []
    return matches[0] if len(matches) == 1 else None


def convert_dmaps(folder: Path, workspace: Path, names: list[str]) -> int:
    """``folder/depth*.dmap`` -> COLMAP geometric maps, matched to ``names`` by path.

    OpenMVS writes the depth map's own size as the image size (smaller than the image
    at ``--resolution-level`` > 0 or past ``--max-resolution``); the maps keep that size,
    which colmask's fusion accepts for a uniformly scaled-down copy of the image.
    """
    sizes = image_sizes(workspace)
    dmaps = list_dmaps(folder)
    seen = set()
    for path in dmaps:
        data = read_dmap(path)
        name = _image_of(data.image_path, names)
        if name is None:
            raise ColmaskError(f"{path} belongs to {data.image_path}, not an image of {workspace}")
        (wd, hd), (wi, hi) = data.image_size, sizes[name]
        if wd > wi or hd > hi or abs(wd * hi - hd * wi) > max(wi, hi):
            raise ColmaskError(
                f"{path} was made for a {wd}x{hd} px image but {name} is {wi}x{hi} px "
                "(not the image or a scaled-down copy of it)"
            )
        check_same_frame(data.depth_size, sizes[name], f"depth map {path}")
        if data.normal is None:
            raise ColmaskError(f"{path} has no normal map (stereo fusion needs one)")
        depth = data.depth.copy()
        normal = data.normal.copy()
        normal[depth <= 0] = 0
        depth[depth <= 0] = 0
        write_array(depth_map_path(workspace, name), depth)
        write_array(normal_map_path(workspace, name), normal)
        seen.add(name)
    missing = [n for n in names if n not in seen]
    if missing:
        raise ColmaskError(
            f"DensifyPointCloud left no depth map for {len(missing)} image(s) in {folder} "
            f"(e.g. {missing[0]}); see DensifyPointCloud.stdout.log there"
        )
    return len(dmaps)


class OpenMVSBackend(ExternalBackend):
    """External OpenMVS DensifyPointCloud, masks in matching and on its outputs."""

    name = "openmvs"
    description = "external OpenMVS InterfaceCOLMAP + DensifyPointCloud, --mask-path masks"

    Options = OpenMVSOptions

    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path:
        from colmask.io.colmap_model import read_model

        workspace = Path(workspace).resolve()  # OpenMVS reads relative paths from its -w folder
        masks_dir = None if masks_dir is None else Path(masks_dir).resolve()
        interface = _binary(self.options, "InterfaceCOLMAP")
        densify = _binary(self.options, "DensifyPointCloud")
        work = workspace / "openmvs"
        if work.exists():  # stale dmaps would be reused by DensifyPointCloud
            shutil.rmtree(work)
        colmap_dir = work / "colmap"
        (colmap_dir / "sparse").mkdir(parents=True)
        rec = read_model(workspace / "sparse")
        to_pinhole(rec)
        rec.write_text(str(colmap_dir / "sparse"))
        os.symlink((workspace / "images").resolve(), colmap_dir / "images", True)
        names = sorted(im.name for im in rec.images.values())
        timeout = self.options.timeout_s
        run_binary(
            [interface, "-i", colmap_dir, "-o", work / "scene.mvs", "--image-folder",
             colmap_dir / "images", "-w", work],
            "OpenMVS InterfaceCOLMAP", work, timeout_s=timeout, cwd=work, error_marker="error:",
        )
        cmd = [densify, work / "scene.mvs", "-w", work, "-o", work / "scene_dense.mvs",
               "--resolution-level", str(self.options.resolution_level), "--remove-dmaps", "0"]
        if masks_dir is not None:
            export_masks(workspace, masks_dir, work / "masks", names)
            cmd += ["--mask-path", work / "masks", "--ignore-mask-label", str(OPENMVS_IGNORE_LABEL)]
        run_binary([*cmd, *self.options.extra_args], "OpenMVS DensifyPointCloud", work,
                   timeout_s=timeout, cwd=work, error_marker="error:")
        convert_dmaps(work, workspace, names)
        stereo = workspace / "stereo"
        write_text(stereo / "fusion.cfg", "".join(f"{n}\n" for n in names))
        return self.finish(workspace, masks_dir, densify)
