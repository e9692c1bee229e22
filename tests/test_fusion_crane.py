"""End to end on crane-small: masked mvs + fuse remove the occluder floaters (slow)."""

from __future__ import annotations

import pytest
import toy_dense_scene as toy

from colmask.dense import run
from colmask.dense.fusion import fuse
from colmask.evaluate.dense import evaluate


@pytest.mark.slow
def test_masks_remove_occluder_floaters(crane_small, tmp_path):
    results = {}
    for cond in ("none", "masked"):
        ws = toy.synth_workspace(crane_small, tmp_path / cond)
        masks = ws / "masks" if cond == "masked" else None
        run(ws, masks, preset="fast", threads=1)
        cloud = fuse(ws, ws / "fused.ply", masks_dir=masks)
        results[cond] = evaluate(
            cloud, crane_small / "gt" / "scene.ply", crane_small / "gt" / "occluder.ply"
        )
    plain, masked = results["none"], results["masked"]
    assert plain["points"] > 0 and masked["points"] > 0
    assert masked["occluder_floaters"] <= 0.05 * max(plain["occluder_floaters"], 1) + 1
    mid = str(plain["middle_tolerance"])
    assert masked["f1"][mid] >= plain["f1"][mid] - 0.02
