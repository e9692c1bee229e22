"""Fusion variants on depth maps computed once: points, and quality where there is ground truth.

    python benchmarks/bench_fusion.py WS -o OUT [--masks DIR] [--seq SEQ] [--reference PLY] \
        --variant paper preset=paper --variant auto --variant no-dynamic dynamic=false

``WS`` is a workspace whose ``stereo`` maps exist (``colmask mvs``, ``bench_mvs.py``,
``bench_real_dense.py``); each ``--variant LABEL [KEY=VALUE ...]`` fuses it with the
``default`` preset changed by the given ``FusionOptions`` fields (``preset=NAME`` starts
from another preset) into ``OUT/LABEL/fused.ply``. With ``--seq`` (a synthetic sequence)
every cloud is evaluated as ``bench_mvs.py`` does (F1 at 0.2 m, occluder-pixel floaters
with the ground-truth masks); with ``--reference`` (a cloud of the same scene, e.g. the
``no-dynamic`` variant or OpenMVS's) its precision / recall against that cloud at 0.5 % of
the reference's bounding-box diagonal. Prints one Markdown row per variant, with
``fuse_report.json``'s ``dynamic`` (applied, which thresholds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path


def parse_value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low == "none":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("workspace", type=Path)
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--masks", type=Path, help="dense-stage masks (colmask fuse --masks)")
    parser.add_argument("--seq", type=Path, help="synthetic sequence with gt/ for the quality")
    parser.add_argument("--reference", type=Path, help="a cloud to measure agreement against")
    parser.add_argument("--variant", nargs="+", action="append", required=True,
                        metavar="LABEL [KEY=VALUE]")
    args = parser.parse_args()

    import numpy as np

    from colmask.dense.fusion import PRESETS, fuse
    from colmask.evaluate.dense import evaluate, evaluate_points
    from colmask.io.ply import read_points

    rows = []
    for label, *changes in args.variant:
        fields = dict(change.split("=", 1) for change in changes)
        base = PRESETS[fields.pop("preset", "default")]
        options = dataclasses.replace(base, **{k: parse_value(v) for k, v in fields.items()})
        cloud = args.out / label / "fused.ply"
        start = time.perf_counter()
        fuse(args.workspace, cloud, masks_dir=args.masks, options=options, overwrite=True)
        seconds = time.perf_counter() - start
        report = json.loads((cloud.parent / "fuse_report.json").read_text())
        c = report["consistency"]
        row = {"variant": label, "points": report["points"], "fuse_s": round(seconds, 1),
               "consistent_share": c["consistent_share"],
               "kept_share_of_consistent": c["kept_share_of_consistent"],
               "dynamic": report.get("dynamic")}
        if args.seq is not None:
            gt = args.seq / "gt"
            ev = evaluate(cloud, gt / "scene.ply", gt / "occluder.ply", masks=gt / "masks")
            mid = str(ev["middle_tolerance"])
            row.update(accuracy=round(ev["accuracy"][mid], 4),
                       completeness=round(ev["completeness"][mid], 4), f1=round(ev["f1"][mid], 4),
                       occluder_pixel_points=ev["occluder_pixel_points"],
                       floaters=ev["occluder_pixel_floaters"], far_points=ev["far_points"])
        if args.reference is not None:
            ref = read_points(args.reference)
            tol = 0.005 * float(np.linalg.norm(ref.max(0) - ref.min(0)))
            ev = evaluate_points(read_points(cloud), ref, tolerances=(tol,))
            key = str(ev["middle_tolerance"])
            row.update(precision=round(ev["accuracy"][key], 4),
                       recall=round(ev["completeness"][key], 4),
                       agreement_f=round(ev["f1"][key], 4))
        rows.append(row)
        (args.out / label / "row.json").write_text(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)
    keys = [k for k in rows[0] if k != "dynamic"]
    print("\n| " + " | ".join(keys) + " | dynamic test |")
    print("|" + " --- |" * (len(keys) + 1))
    for r in rows:
        chosen = r["dynamic"] or {}
        print("| " + " | ".join(str(r.get(k, "-")) for k in keys)
              + f" | {chosen.get('applied', '-')} ({chosen.get('rule', '-')}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
