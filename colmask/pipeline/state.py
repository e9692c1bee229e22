"""What a ``colmask run`` records about its options, and how a rerun reads that record.

``RunOptions`` is the whole run; ``WORK/.run_state.json`` holds, per stage, the options its
outputs depend on (:func:`stage_options`) and whether it finished (:func:`read_state`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from colmask.errors import ColmaskError
from colmask.io.binary import read_json


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """What ``colmask run`` does; every method in ``colmask compare`` shares one of these."""

    segmenter: str = "geometry"  # mask generator (`colmask plugins`)
    segmenter_options: dict[str, Any] | None = None  # e.g. {"masks_from": ...} for `folder`
    mask_preset: str = "paper"  # prompt / segmentation preset
    sfm_preset: str = "paper"  # COLMAP settings, Table A1
    mvs_preset: str = "default"  # PatchMatch settings (`paper`: Table A1, `fast`: quick runs)
    backend: str = "patchmatch"  # MVS backend
    #: the backend's own options (--mvs-option KEY=VALUE; `colmask plugins NAME` lists them)
    backend_options: dict[str, Any] | None = None
    device: str = "cpu"  # cpu, cuda or cuda:N, for the MVS backend (--mvs-device)
    sparse_masks: bool = True  # feature + correspondence filtering in SfM (section 3.3)
    dense_masks: bool = True  # masked cost, anchors and fusion in MVS (section 3.4)
    mask_margin: float | None = None  # dense-stage occluder growth (None: 3, docs/dense.md)
    camera_model: str | None = None  # e.g. PINHOLE; None = the preset's
    camera_params: str | None = None  # "fx,fy,cx,cy"; None = estimated
    # APD's dynamic-consistency test in fusion: None = thresholds chosen from the maps, True =
    # Table A1's always, False = none (docs/dense.md)
    fuse_dynamic: bool | None = None
    fuse_average: bool = True  # fused points: mean of their supporting pixels (ACMM)
    refine_masks: bool = False  # pose-aware second mask pass from the first SfM (docs/masks.md)
    #: where the depth stage's tasks run: None = $COLMASK_SCHEDULER, else local job processes;
    #: "local:N" or a Dask scheduler's address (docs/scale-out.md)
    scheduler: str | None = None



#: the stages in order, and the RunOptions fields each reads itself
STAGES = ("masks", "sfm", "depth", "fusion")
STAGE_OPTIONS = {
    "masks": ("segmenter", "segmenter_options", "mask_preset"),
    "sfm": ("sfm_preset", "camera_model", "camera_params", "sparse_masks"),
    "depth": ("backend", "backend_options", "mvs_preset", "dense_masks", "mask_margin"),
    "fusion": ("fuse_dynamic", "fuse_average"),
}
#: stages whose outputs take hours on a real sequence: other options are refused, not redone
COSTLY = ("sfm", "depth")
#: how the command line sets each recorded option, for the messages
FLAGS = {
    "images": "IMAGES", "segmenter": "--segmenter",
    "segmenter_options": "--masks-from/--device/--checkpoint/--option",
    "mask_preset": "--preset", "sfm_preset": "--sfm-preset", "camera_model": "--camera-model",
    "camera_params": "--camera-params", "sparse_masks": "--no-sparse-masks",
    "backend": "--backend", "backend_options": "--mvs-option", "mvs_preset": "--mvs-preset",
    "dense_masks": "--no-dense-masks",
    "mask_margin": "--mask-margin", "fuse_dynamic": "--dynamic/--no-dynamic",
    "fuse_average": "--average/--no-average", "device": "--mvs-device",
    "refine_masks": "--refine-masks", "scheduler": "--scheduler",
}
#: options that change how fast a stage runs, not what it writes (within float rounding):
#: the MVS device, and the segmenter's (``segmenter_options["device"]``)
SPEED_ONLY = ("device", "scheduler")


def read_record(path: Path) -> dict:
    """A report or record of an earlier run; a corrupt one is one ColmaskError naming it."""
    return read_json(path, "run record") if path.is_file() else {}


def read_state(path: Path) -> dict:
    """``WORK/.run_state.json`` as :func:`_run_locked` writes it, ``{"stages": {STAGE:
    {"options": {...}, "finished": bool}}}``; a record that is no JSON or of another shape
    (hand-edited, another version's) is one ColmaskError naming it, not a KeyError later."""
    if not path.is_file():
        return {"stages": {}}
    again = "rerun with --overwrite to start again"
    try:
        state = read_json(path, "run state record")
    except ColmaskError as exc:
        raise ColmaskError(f"{exc}; {again}") from exc

    def wrong(where: str, value: Any, expected: str) -> ColmaskError:
        held = "missing or null" if value is None else type(value).__name__
        return ColmaskError(
            f"corrupt run state record {path}: {where} is {held}, expected {expected}; {again}"
        )

    stages = state.get("stages")
    if not isinstance(stages, dict):
        raise wrong("stages", stages, "an object of stages")
    for stage, record in stages.items():
        if stage not in STAGES:
            raise ColmaskError(f"corrupt run state record {path}: unknown stage {stage!r} "
                               f"(valid: {', '.join(STAGES)}); {again}")
        if not isinstance(record, dict):
            raise wrong(f"stages.{stage}", record, "an object")
        if not isinstance(record.get("options"), dict):
            raise wrong(f"stages.{stage}.options", record.get("options"), "an object")
        if not isinstance(record.get("finished"), bool):
            raise wrong(f"stages.{stage}.finished", record.get("finished"), "true or false")
    return state


def as_json(obj: Any) -> Any:
    """``obj`` as it reads back from a report (paths become strings, tuples lists)."""
    return json.loads(json.dumps(obj, default=str))


def stage_options(options: RunOptions, images: Path, stage: str) -> dict[str, Any]:
    """What ``stage``'s outputs depend on: its own options, those of the stages it reads
    (masks only where that stage uses them) and the image folder; JSON values."""
    own = {name: getattr(options, name) for name in STAGE_OPTIONS[stage]}
    if "segmenter_options" in own:  # a None value is no option at all (make_segmenter)
        own["segmenter_options"] = {  # a folder given relative to the cwd is the same folder
            k: str(Path(v).resolve()) if isinstance(v, Path) else v
            for k, v in (options.segmenter_options or {}).items()
            if v is not None and k not in SPEED_ONLY
        }
    if "backend_options" in own and not own["backend_options"]:  # recorded only when given:
        del own["backend_options"]  # older records hold no such key and stay valid
    if stage in ("masks", "sfm"):
        own["images"] = str(images.resolve())
    if stage == "sfm" and options.refine_masks:  # recorded only when on: older records hold
        own["refine_masks"] = True  # no such key and stay valid
    upstream = {
        "masks": [],
        "sfm": ["masks"] if options.sparse_masks else [],
        "depth": ["sfm"] + (["masks"] if options.dense_masks else []),
        "fusion": ["depth"],
    }[stage]
    for before in upstream:
        own.update(stage_options(options, images, before))
    return as_json(dict(sorted(own.items())))


def describe_changes(recorded: dict[str, Any], wanted: dict[str, Any]) -> str:
    """``--flag old -> new`` for each option that differs, for a one-line message."""
    order = list(FLAGS)
    keys = sorted(set(recorded) | set(wanted),
                  key=lambda k: order.index(k) if k in order else len(order))
    return ", ".join(
        f"{FLAGS.get(k, k)} {recorded.get(k)!r} -> {wanted.get(k)!r}"
        for k in keys if recorded.get(k) != wanted.get(k)
    )


