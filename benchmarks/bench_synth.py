"""Render speed of ``colmask synth``: frames per second, and where the time goes.

    python benchmarks/bench_synth.py [--preset crane-easy] [--frames N] [--threads 2]

Target (issue 3): crane-easy at 640x360 renders at >= 5 frames/s on 2 CPU cores,
measured end to end (render + ground truth + file writes). ``--threads`` caps the
ray-casting threads so a bigger machine reports the 2-core number.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="crane-easy")
    parser.add_argument("--frames", type=int)
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (0 = all)")
    parser.add_argument("--profile", action="store_true", help="print the top cProfile entries")
    args = parser.parse_args()
    if args.threads:
        # Embree/TBB inside Open3D and OpenCV honour these when set before import
        for var in ("OMP_NUM_THREADS", "TBB_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[var] = str(args.threads)
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.threads]))
    os.environ.setdefault("COLMASK_PROGRESS", "0")

    import cv2

    from colmask.synth import generate
    from colmask.synth.presets import resolve

    if args.threads:
        cv2.setNumThreads(args.threads)
    options = resolve(args.preset, frames=args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu_start = time.perf_counter(), time.process_time()
        if args.profile:
            import cProfile
            import pstats

            profiler = cProfile.Profile()
            profiler.runcall(generate, Path(tmp) / "seq", preset=args.preset, frames=args.frames)
            pstats.Stats(profiler).sort_stats("cumulative").print_stats(25)
        else:
            generate(Path(tmp) / "seq", preset=args.preset, frames=args.frames)
        seconds = time.perf_counter() - start
        cpu = time.process_time() - cpu_start
    load = os.getloadavg()[0]
    # on a shared machine the wall clock mostly measures the neighbours; CPU seconds per
    # frame (all threads) bound what an idle machine would do
    print(f"{args.preset}: {options.frames} frames at {options.width}x{options.height} in "
          f"{seconds:.1f} s = {options.frames / seconds:.2f} frames/s wall; "
          f"{cpu / options.frames:.3f} CPU s/frame = {options.frames / cpu:.2f} frames per "
          f"CPU second (threads {args.threads or 'all'}, cores visible "
          f"{len(os.sched_getaffinity(0))}, load average {load:.1f})")


if __name__ == "__main__":
    main()
