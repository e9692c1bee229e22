"""``example-max-depth``: COLMAP depth maps masked, and depths beyond ``max_depth`` dropped."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from colmask.dense.depth_filters import ColmapDepthFilter, list_colmap_maps
from colmask.errors import ColmaskError
from colmask.interfaces import option
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array, write_array


class MaxDepthFilter(ColmapDepthFilter):
    """The built-in ``colmap`` filter (the masks), then every depth beyond ``max_depth`` and
    its normal set to 0 (no depth)."""

    name = "example-max-depth"
    description = "COLMAP maps masked, depths beyond max_depth dropped (the tutorial's filter)"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        max_depth: float = option(100.0, "depths beyond this are dropped", unit="m")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        if self.options.max_depth <= 0:
            raise ColmaskError(f"max_depth must be positive, got {self.options.max_depth}")
        self._dropped = 0

    def filter(self, workspace: Path, masks_dir: Path, out: Path, *,
               in_place: bool = False) -> Path:
        out = super().filter(workspace, masks_dir, out, in_place=in_place)
        root = Path(workspace) if in_place else Path(out)  # where the masked maps are now
        self._dropped = 0
        for name, kind in list_colmap_maps(root / "stereo"):
            depth = read_array(depth_map_path(root, name, kind))  # [H x W] m, 0 = none
            normal = read_array(normal_map_path(root, name, kind))  # [H x W x 3]
            far = depth > self.options.max_depth
            if far.any():
                depth[far], normal[far] = 0.0, 0.0
                write_array(depth_map_path(root, name, kind), depth)
                write_array(normal_map_path(root, name, kind), normal)
            self._dropped += int(far.sum())
        return out

    def report(self) -> dict[str, Any]:
        return {**super().report(), "depths_beyond_max": self._dropped}
