"""Per-image PatchMatch speed: one reference view, photometric + geometric pass, in-process.

    python benchmarks/bench_patchmatch.py -o /tmp/bench_pm --preset fast --threads 1
    python benchmarks/bench_patchmatch.py -o /tmp/bench_pm --preset fast --threads 2
    python benchmarks/bench_patchmatch.py -o /tmp/bench_pm --preset fast --compile
    python benchmarks/bench_patchmatch.py -o /tmp/bench_pm --preset paper --repeat 1 --seed 1
    python benchmarks/bench_patchmatch.py -o /tmp/bench_pm --preset paper --kernel torch
    python benchmarks/bench_patchmatch.py -o /tmp/bench_pm --preset paper --frames 4 \
        --size 1882x1056 --view 1 --repeat 0

The sequence is crane-easy's whole trajectory in ``--frames`` frames, as in
``bench_mvs.py --frames 12``, with its undistorted workspace built from the true
model. The reference is frame ``--view`` with its 4 best sources, masked by the
GT masks. The geometric pass reads the sources' GT depth as their photometric
maps: the work done is the same, only the consistency values differ. One
untimed run warms up (and, with ``--compile``, compiles); then the best of
``--repeat`` timed runs is printed with its CPU time. Accuracy is the share of
valid pixels within 1 % of ``gt/depth``; the process's peak RSS is printed too (one
reference, both passes, the frame cache). ``PYTHONPATH=<checkout of another commit>``
times that commit's code with the same harness.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--scene", default="crane-easy")
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--size", help="WxH, default: the scene's")
    parser.add_argument("--view", type=int, default=5)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--kernel", choices=("auto", "native", "torch"),
                        help="PatchMatchOptions.kernel (colmask mvs --kernel); default: auto")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0,
                        help="PatchMatchOptions.seed (colmask mvs --seed): the run-to-run spread")
    args = parser.parse_args()

    import torch

    from colmask.dense.patchmatch.estimator import PatchMatch
    from colmask.dense.patchmatch.frames import FrameCache
    from colmask.dense.patchmatch.options import PRESETS
    from colmask.dense.validity import DenseMasks
    from colmask.dense.views import ViewSelectionOptions, depth_range, rank_sources
    from colmask.dense.workspace import read_workspace
    from colmask.reports.timing import peak_rss_mib
    from colmask.synth import generate

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_mvs import workspace

    torch.set_num_threads(args.threads)
    tag = f"{args.scene}-{args.frames}" + (f"-{args.size}" if args.size else "")
    size = tuple(int(v) for v in args.size.split("x")) if args.size else None
    seq = args.out / tag / "sequence"
    if not (seq / "gt" / "meta.json").is_file():
        generate(seq, preset=args.scene, seed=0, frames=args.frames, size=size, overwrite=True)
    ws_dir = workspace(seq, args.out / tag / "workspace")
    options = PRESETS[args.preset]
    if args.compile:  # only named when asked: the script also times older commits
        options = replace(options, compile=True)
    if args.seed:
        options = replace(options, seed=args.seed)
    if args.kernel:
        options = replace(options, kernel=args.kernel)
    ws = read_workspace(ws_dir)
    view = ws.views[args.view]
    ranked = rank_sources(ws, view, ViewSelectionOptions(max_candidates=options.max_candidates,
                                                         num_sources=options.num_sources))
    sources = [ws.views[i] for i, _ in ranked[: options.num_sources]]
    masks = DenseMasks(ws, seq / "gt" / "masks")  # the default margin, as colmask mvs
    cache = FrameCache(ws, masks, torch.device("cpu"), options.source_cache)

    def frames(v):
        return [cache.get(v, s) for s in options.scales]

    full = None if options.scales[-1] == 1 else cache.get(view, 1)
    src_frames = [frames(v) for v in sources]
    src_depths = [np.load(seq / "gt" / "depth" / f"{Path(v.name).stem}.npy").astype(np.float32)
                  for v in sources]
    rng = depth_range(ws, view, options.depth_range_scale)
    pm = PatchMatch(options, "cpu")

    def once():
        photo = pm.estimate(frames(view), src_frames, rng, seed=view.index, full=full)
        return pm.estimate(frames(view), src_frames, rng, seed=view.index, init=photo,
                           source_depths=src_depths, full=full)

    start = time.perf_counter()
    result = once()
    warm = time.perf_counter() - start
    best = None if args.repeat else (warm, float("nan"))  # --repeat 0: the first run only
    for _ in range(args.repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        result = once()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        if best is None or wall < best[0]:
            best = (wall, cpu)
    truth = np.load(seq / "gt" / "depth" / f"{Path(view.name).stem}.npy")
    ok = (result.depth > 0) & (truth > 0)
    within = np.abs(result.depth[ok] - truth[ok]) / truth[ok] < 0.01
    print(f"{args.preset} {view.width}x{view.height} threads={args.threads} "
          f"compile={args.compile} kernel={pm.native and 'native' or 'torch'}: "
          f"{best[0]:.2f} s wall, {best[1]:.2f} CPU-s per image "
          f"(best of {args.repeat}; first run {warm:.1f} s); valid {ok.mean():.3f}, "
          f"within 1 % of GT {within.sum() / max((truth > 0).sum(), 1):.3f}; "
          f"peak RSS {peak_rss_mib():.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
