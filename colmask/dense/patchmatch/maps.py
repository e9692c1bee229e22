"""Where the built-in PatchMatch keeps each image's maps, and reading and writing them.

Per image and pass (``kind``: photometric or geometric): COLMAP's depth and normal
maps, beside them ``cost_maps/`` (aggregated NCC cost, 2 = none), ``weak_maps/``
(1 = unreliable pixel) and, for the geometric pass, ``confidence_maps/``
(1 - cost, clipped to [0, 1]). The depth map is written last: its presence means
the image's pass is complete.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colmask.dense.patchmatch.frames import DepthResult
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array, write_array


def map_path(workspace: Path, folder: str, name: str, kind: str) -> Path:
    """``stereo/<folder>/<name>.<kind>.bin`` of ``workspace``."""
    return Path(workspace) / "stereo" / folder / f"{name}.{kind}.bin"


def paths(workspace: Path, name: str, kind: str) -> dict[str, Path]:
    """The files of ``name``'s ``kind`` pass, the depth map last."""
    return {
        "normal": normal_map_path(workspace, name, kind),
        "cost": map_path(workspace, "cost_maps", name, kind),
        "weak": map_path(workspace, "weak_maps", name, kind),
        "depth": depth_map_path(workspace, name, kind),  # last: its presence means complete
    }


def read_result(workspace: Path, name: str, kind: str) -> DepthResult:
    """The maps a finished pass wrote; a corrupt file raises naming itself."""
    p = paths(workspace, name, kind)
    return DepthResult(
        depth=read_array(p["depth"]),
        normal=read_array(p["normal"]),
        cost=read_array(p["cost"]),
        weak=read_array(p["weak"]) > 0.5,
    )


def write_result(workspace: Path, name: str, kind: str, res: DepthResult) -> None:
    """Write ``res`` as ``name``'s ``kind`` maps, atomically, the depth map last."""
    p = paths(workspace, name, kind)
    write_array(p["normal"], res.normal)
    write_array(p["cost"], res.cost)
    write_array(p["weak"], res.weak.astype(np.float32))
    if kind == "geometric":
        write_array(map_path(workspace, "confidence_maps", name, kind), np.clip(1 - res.cost, 0, 1))
    write_array(p["depth"], res.depth)


def complete(workspace: Path, name: str, kind: str) -> bool:
    """Whether every map of ``name``'s ``kind`` pass exists."""
    return all(path.is_file() for path in paths(workspace, name, kind).values())

