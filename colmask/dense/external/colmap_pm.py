"""``colmap``: COLMAP's PatchMatch stereo through pycolmap, then colmask's mask filter.

COLMAP's PatchMatch ignores masks (colmap#2485), so as with APD-MVS, colmask
applies them to its outputs (masked depth and normal values zeroed) and in
fusion (``colmask fuse --masks``); the built-in backend uses them in matching.
pycolmap's PyPI wheels have no CUDA, and ``patch_match_stereo`` needs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from colmask.dense.external.process import ExternalBackend
from colmask.errors import ColmaskError
from colmask.files import write_text
from colmask.interfaces import MVSOptions, option


def require_cuda_pycolmap():
    import pycolmap

    if not getattr(pycolmap, "has_cuda", False):
        raise ColmaskError(
            f"the 'colmap' MVS backend needs pycolmap built with CUDA; pycolmap "
            f"{pycolmap.__version__} here has none (PyPI wheels never do). Use the built-in "
            "backend (--backend patchmatch), or run COLMAP's patch_match_stereo elsewhere and "
            "apply the masks with `colmask filter-depth`"
        )
    return pycolmap


def write_patch_match_config(workspace: Path) -> Path:
    """``stereo/patch-match.cfg`` with COLMAP's automatic sources for every image, unless
    there is one: image_undistorter writes it, other workspaces may lack it."""
    from colmask.io.colmap_model import read_model

    config = workspace / "stereo" / "patch-match.cfg"
    if not config.is_file():
        names = sorted(im.name for im in read_model(workspace / "sparse").images.values())
        write_text(config, "".join(f"{n}\n__auto__, 20\n" for n in names))
    return config


@dataclass(frozen=True, kw_only=True)
class ColmapOptions(MVSOptions):
    """``preset`` is not mapped onto COLMAP's options (they are not the paper's method)."""

    device: str = option("cuda", "cuda or cuda:N: the GPU COLMAP runs on")
    depth_range: tuple[float, float] | None = option(
        None, "MIN MAX: PatchMatchOptions depth_min, depth_max", unit="m")
    max_image_size: int | None = option(
        None, "PatchMatchOptions.max_image_size (None: COLMAP's)", unit="px")
    window_radius: int | None = option(
        None, "PatchMatchOptions.window_radius (None: COLMAP's)", unit="px")
    num_iterations: int | None = option(None, "PatchMatchOptions.num_iterations")
    patch_match: dict = option(
        default_factory=dict, help="any other pycolmap.PatchMatchOptions field, a JSON "
        "object, e.g. {\"filter_min_ncc\": 0.2}")


class ColmapPatchMatchBackend(ExternalBackend):
    """pycolmap.patch_match_stereo (CUDA), geometric maps, then colmask's mask filter."""

    name = "colmap"
    description = "COLMAP PatchMatch stereo via pycolmap (needs CUDA); masks on outputs only"
    Options = ColmapOptions

    def patch_match_options(self) -> dict[str, Any]:
        """The pycolmap.PatchMatchOptions fields this backend sets."""
        o = self.options
        out = {k: getattr(o, k) for k in ("max_image_size", "window_radius", "num_iterations")
               if getattr(o, k) is not None}
        out.update(o.patch_match)
        if o.depth_range is not None:
            out["depth_min"], out["depth_max"] = o.depth_range
        gpu = o.device.partition(":")[2]
        if gpu:
            out.setdefault("gpu_index", gpu)
        return out

    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path:
        pycolmap = require_cuda_pycolmap()
        workspace = Path(workspace)
        options = pycolmap.PatchMatchOptions()
        options.geom_consistency = True
        for key, value in self.patch_match_options().items():
            if not hasattr(options, key):
                raise ColmaskError(f"unknown COLMAP PatchMatch option {key!r}")
            setattr(options, key, value)
        write_patch_match_config(workspace)
        try:
            pycolmap.patch_match_stereo(workspace, workspace_format="COLMAP", options=options)
        except Exception as exc:  # pycolmap raises ValueError/RuntimeError from C++ checks
            raise ColmaskError(f"COLMAP patch_match_stereo failed on {workspace}: {exc}") from exc
        return self.finish(workspace, masks_dir, Path(pycolmap.__file__))
