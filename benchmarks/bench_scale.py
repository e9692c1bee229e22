"""Scale-out benchmark: the masks and depth stages on 1 and 2 Dask workers, against the
local default, in one run.

    python benchmarks/bench_scale.py -o OUT --scene crane-easy --frames 12 --rounds 2
    python benchmarks/bench_scale.py -o OUT --stage masks --frames 60 --rounds 2

One synthetic sequence. ``--stage depth``: one undistorted workspace built from its true
model (``bench_mvs.workspace``), then ``colmask mvs`` on a fresh copy of it under each
condition; ``--stage masks``: ``colmask masks`` of its images into a fresh folder. The
conditions run in alternating rounds, so that a noisy shared machine hits each alike:

- ``local-1`` / ``local-2``: the local default (no Dask): ``mvs --jobs 1`` / ``--jobs 2``;
  the mask stage has one local form (one streaming process), run as ``local-1``;
- ``dask-1`` / ``dask-2``: ``--scheduler local:1`` / ``local:2`` (an in-process
  LocalCluster of 1 or 2 worker processes).

Every depth run has one torch thread per job (``--threads 1``), the same seed and preset.
The figures are ratios of the median wall times within this one run: the speed-up from 1
to 2 Dask workers (target >= 1.8 for the depth stage) and Dask's overhead against the
local default with the same parallelism (target <= 5 %). Every condition's outputs are
compared byte for byte with the first condition's. The load average is printed beside
each time.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_mvs import colmask, workspace  # noqa: E402

CONDITIONS = {
    "local-1": ["--jobs", "1"],
    "local-2": ["--jobs", "2"],
    "dask-1": ["--scheduler", "local:1"],
    "dask-2": ["--scheduler", "local:2"],
}


def _same_outputs(a: Path, b: Path, pattern: str) -> bool:
    files = sorted(a.rglob(pattern))
    return bool(files) and all(
        filecmp.cmp(f, b / f.relative_to(a), shallow=False) for f in files)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--scene", default="crane-easy", help="colmask synth preset")
    parser.add_argument("--frames", type=int, default=12, help="frames of the sequence")
    parser.add_argument("--preset", default="fast", help="colmask mvs --preset")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each condition")
    parser.add_argument("--conditions", nargs="+", choices=CONDITIONS,
                        help="default: all for depth; local-1, dask-1, dask-2 for masks")
    parser.add_argument("--stage", choices=("depth", "masks"), default="depth")
    parser.add_argument("--mask-preset", default="paper", help="colmask masks --preset")
    args = parser.parse_args()
    if args.conditions is None:
        args.conditions = (list(CONDITIONS) if args.stage == "depth"
                           else ["local-1", "dask-1", "dask-2"])
    if args.stage == "masks" and "local-2" in args.conditions:
        parser.error("the mask stage has no --jobs: its local default is local-1")

    seq = args.out / "scene"
    if not (seq / "gt" / "meta.json").is_file():
        from colmask import synth

        synth.generate(seq, preset=args.scene, seed=0, frames=args.frames, overwrite=True)
    base = workspace(seq, args.out / "workspace") if args.stage == "depth" else None
    times: dict[str, list[float]] = {c: [] for c in args.conditions}
    #: the stage's own total from its report (mvs_report.json, masks_report.json): the wall
    #: time less the command's start (imports, process spawn), which a long run amortises
    stage: dict[str, list[float]] = {c: [] for c in args.conditions}
    for round_ in range(args.rounds):
        for condition in args.conditions:
            ws = args.out / f"{args.stage}-{condition}"
            shutil.rmtree(ws, ignore_errors=True)
            load = os.getloadavg()[0]
            if args.stage == "depth":
                shutil.copytree(base, ws)
                seconds = colmask("mvs", str(ws), "--preset", args.preset, "--masks",
                                  str(seq / "gt" / "masks"), "--threads", "1", "--seed", "0",
                                  *CONDITIONS[condition])
            else:
                scheduler = [] if condition == "local-1" else CONDITIONS[condition]
                seconds = colmask("masks", str(seq / "images"), "-o", str(ws),
                                  "--preset", args.mask_preset, *scheduler)
            times[condition].append(seconds)
            report = ws / ("mvs_report.json" if args.stage == "depth" else "masks_report.json")
            own = json.loads(report.read_text()).get("seconds", {})
            stage[condition].append(float(own.get("total") or sum(own.values())))
            print(f"round {round_ + 1} {args.stage} {condition}: {seconds:.1f} s wall, "
                  f"{stage[condition][-1]:.1f} s in the stage (load {load:.1f})", flush=True)
            if condition != args.conditions[0]:
                first = args.out / f"{args.stage}-{args.conditions[0]}"
                same = _same_outputs(first, ws, "*.bin" if args.stage == "depth" else "*.png")
                print(f"  outputs identical to {args.conditions[0]}'s: {same}", flush=True)
            if round_ + 1 < args.rounds or condition != args.conditions[-1]:
                time.sleep(1)
    median = {c: statistics.median(t) for c, t in times.items()}
    inside = {c: statistics.median(t) for c, t in stage.items()}
    out = {"stage": args.stage, "median_s": median, "times_s": times,
           "stage_median_s": inside, "frames": args.frames,
           "preset": args.preset if args.stage == "depth" else args.mask_preset,
           "scene": args.scene}
    for label, m in (("wall", median), ("stage", inside)):
        if {"dask-1", "dask-2"} <= set(m):
            out[f"{label}_dask_speedup_1_to_2"] = round(m["dask-1"] / m["dask-2"], 3)
        if {"dask-2", "local-1"} <= set(m):
            out[f"{label}_dask_2_vs_local_1"] = round(m["local-1"] / m["dask-2"], 3)
        for n in ("1", "2"):
            if {f"dask-{n}", f"local-{n}"} <= set(m):
                out[f"{label}_dask_overhead_{n}"] = round(m[f"dask-{n}"] / m[f"local-{n}"] - 1, 3)
    print(json.dumps(out, indent=2))
    (args.out / f"bench_scale_{args.stage}.json").write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
