"""A synthetic tower-crane benchmark with ground truth (``colmask synth``).

A construction site seen from a camera on the crane trolley, 20-100 m up,
looking down; hook block, hook, cable falls and an optional load hang below the
trolley and stay nearly still in the image. Rendered by ray casting
(``render.py``) with ground truth for everything: occluder masks, the frame
border, true poses as a COLMAP model with true points and tracks, scene depth
without occluders, and point clouds of scene and occluders. The layout on disk
is CONTRACTS.md "Synthetic sequence layout".

Pipeline: ``presets`` -> ``camera_path`` (poses) -> ``scene`` (static site) ->
``occluders`` (per-frame hook rig) -> ``render`` -> ``imaging`` (camera body) ->
``ground_truth`` (model and clouds), driven by ``sequence.generate``.

Importing this package is cheap (the CLI builds its parser from ``PRESETS``);
Open3D and the renderer load on first use of ``generate`` or ``build_world``.
"""

from __future__ import annotations

from pathlib import Path

from colmask.errors import ColmaskError
from colmask.io.binary import read_json
from colmask.synth.presets import PRESETS, SynthOptions

__all__ = ["PRESETS", "SynthOptions", "World", "build_world", "calibration", "frame_name",
           "generate"]

_LAZY = ("World", "build_world", "frame_name", "generate")


def __getattr__(name: str):
    if name in _LAZY:
        from colmask.synth import sequence

        return getattr(sequence, name)
    raise AttributeError(f"module 'colmask.synth' has no attribute {name!r}")


def calibration(gt: str | Path) -> tuple[str, str]:
    """``(camera model, "fx,fy,cx,cy")`` of a synthetic sequence, from ``gt/meta.json``: the
    intrinsics a calibrated rig would hand to ``colmask sfm --camera-params``."""
    path = Path(gt) / "meta.json"
    camera = read_json(path, "synthetic sequence metadata").get("camera")
    try:
        return camera["model"], ",".join(f"{p:.6f}" for p in camera["params"])
    except (TypeError, KeyError, ValueError) as exc:  # valid JSON of another shape
        raise ColmaskError(
            f"corrupt synthetic sequence metadata {path}: no camera model and params"
        ) from exc
