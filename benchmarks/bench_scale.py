"""Scale-out benchmark: the depth stage on 1 and 2 Dask workers against the local default.

    python benchmarks/bench_scale.py -o OUT --scene crane-easy --frames 12 --rounds 2

One synthetic sequence, one undistorted workspace built from its true model
(``bench_mvs.workspace``), then ``colmask mvs`` on a fresh copy of it under each
condition, in alternating rounds so that a noisy shared machine hits every condition
alike:

- ``local-1`` / ``local-2``: the local default (job processes, no Dask), ``--jobs 1`` / 2;
- ``dask-1`` / ``dask-2``: ``--scheduler local:1`` / ``local:2`` (an in-process
  LocalCluster of 1 or 2 worker processes).

Every run has one torch thread per job (``--threads 1``), the same seed and preset. The
figures are ratios of the median wall times within this one run: the speed-up from 1 to
2 Dask workers (target >= 1.8) and Dask's overhead against the local default with the
same parallelism (target <= 5 %). The depth maps of every condition are compared byte
for byte with ``local-1``'s. The load average is printed beside each time.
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


def _same_maps(a: Path, b: Path) -> bool:
    maps = sorted((a / "stereo").rglob("*.bin"))
    return bool(maps) and all(
        filecmp.cmp(m, b / m.relative_to(a), shallow=False) for m in maps)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--scene", default="crane-easy", help="colmask synth preset")
    parser.add_argument("--frames", type=int, default=12, help="frames of the sequence")
    parser.add_argument("--preset", default="fast", help="colmask mvs --preset")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each condition")
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    args = parser.parse_args()

    seq = args.out / "scene"
    if not (seq / "gt" / "meta.json").is_file():
        from colmask import synth

        synth.generate(seq, preset=args.scene, seed=0, frames=args.frames, overwrite=True)
    base = workspace(seq, args.out / "workspace")
    times: dict[str, list[float]] = {c: [] for c in args.conditions}
    for round_ in range(args.rounds):
        for condition in args.conditions:
            ws = args.out / f"run-{condition}"
            shutil.rmtree(ws, ignore_errors=True)
            shutil.copytree(base, ws)
            load = os.getloadavg()[0]
            seconds = colmask("mvs", str(ws), "--preset", args.preset, "--masks",
                              str(seq / "gt" / "masks"), "--threads", "1", "--seed", "0",
                              *CONDITIONS[condition])
            times[condition].append(seconds)
            print(f"round {round_ + 1} {condition}: {seconds:.1f} s (load {load:.1f})",
                  flush=True)
            if condition != args.conditions[0]:
                same = _same_maps(args.out / f"run-{args.conditions[0]}", ws)
                print(f"  maps identical to {args.conditions[0]}'s: {same}", flush=True)
            if round_ + 1 < args.rounds or condition != args.conditions[-1]:
                time.sleep(1)
    median = {c: statistics.median(t) for c, t in times.items()}
    out = {"median_s": median, "times_s": times, "frames": args.frames,
           "preset": args.preset, "scene": args.scene}
    if {"dask-1", "dask-2"} <= set(median):
        out["dask_speedup_1_to_2"] = round(median["dask-1"] / median["dask-2"], 3)
    for n in ("1", "2"):
        if {f"dask-{n}", f"local-{n}"} <= set(median):
            out[f"dask_overhead_{n}"] = round(median[f"dask-{n}"] / median[f"local-{n}"] - 1, 3)
    print(json.dumps(out, indent=2))
    (args.out / "bench_scale.json").write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
