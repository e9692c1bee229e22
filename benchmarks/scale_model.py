"""Scale-out cost model: a ``bench_scale.py`` run's per-task times and bytes, projected to
the paper's sequences (300 frames at 1882x1056) on 1, 8 and 32 Dask workers.

    python benchmarks/bench_scale.py -o OUT --preset paper --rounds 2
    python benchmarks/bench_scale.py -o MASKS_OUT --stage masks --frames 60 --rounds 2
    python benchmarks/scale_model.py OUT [--masks-run MASKS_OUT] [--workers 1 8 32]

What it measures, from OUT (nothing here is assumed where the run has it):

- per depth task (one reference view; ``mvs_report.json`` of the ``local-1`` run): the
  photometric and geometric seconds, and the bytes it reads (its image and mask, its
  sources' images; in the geometric pass its own and its sources' photometric depth and
  normal maps) and writes (every map of the view);
- Dask's cost per view: the ``dask-1`` run's stage seconds less ``local-1``'s, per view;
  its fixed cost (cluster start, imports on the workers): the rest of the wall difference;
- fusion, the serial reduce: ``colmask fuse`` on the ``local-1`` workspace, run once here
  (the seconds of its ``fuse_report.json``: without the command's start);
- masks (``--masks-run``, the ``--stage masks`` run): seconds per frame of ``local-1``,
  and Dask's share on top of it (``dask-2`` against ``local-1`` / 2).

What it assumes (stated in the printout and in docs/scale-out.md):

- depth and fusion times and map bytes grow with the pixel count (PatchMatch is per pixel;
  the source views per task and the iterations stay the same); mask times do not (the
  cues run at 640 px, SIFT at 800 px, whatever the input: docs/benchmarks.md measures
  0.42 s per 1882x1056 image);
- SfM runs serially (one SQLite writer) at ``--sfm-s-per-frame`` seconds per frame at the
  run's size (default 0.468: crane-easy, 60 frames, colmask's masks, docs/benchmarks.md),
  scaled by the pixel count too (SIFT extraction dominates; an upper bound for matching);
- a worker is one process with one thread, like the run's; "1 worker" is the local
  default (no Dask costs), more are Dask workers; the shared filesystem gives each worker
  ``--bandwidth`` MB/s (default 100), and transfers do not overlap compute.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_mvs import colmask  # noqa: E402

TARGET_FRAMES = 300
TARGET_SIZE = (1882, 1056)
#: the maps each view writes (``colmask.dense.patchmatch.maps``)
MAP_FOLDERS = ("depth_maps", "normal_maps", "cost_maps", "confidence_maps", "weak_maps")


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else 0


def depth_tasks(ws: Path, masks: Path | None) -> list[dict]:
    """Per view of a finished depth workspace: seconds, bytes read and bytes written."""
    report = json.loads((ws / "mvs_report.json").read_text())
    stereo, images = ws / "stereo", ws / "images"
    tasks = []
    for name, view in report["per_image"].items():
        sources = view["sources"]
        read = _size(images / name) + sum(_size(images / s) for s in sources)
        if masks is not None:
            read += _size(masks / f"{name}.png")
        for s in [name, *sources]:  # the geometric pass
            read += sum(_size(stereo / f / f"{s}.photometric.bin")
                        for f in ("depth_maps", "normal_maps"))
        written = sum(_size(p) for f in MAP_FOLDERS for p in (stereo / f).glob(f"{name}.*"))
        tasks.append({"view": name, "seconds": view["photometric_s"] + view["geometric_s"],
                      "read_bytes": read, "written_bytes": written})
    return tasks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="the bench_scale.py -o folder")
    parser.add_argument("--masks-run", type=Path, help="a bench_scale.py --stage masks -o folder")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--sfm-s-per-frame", type=float, default=0.468,
                        help="serial SfM seconds per frame at the run's size")
    parser.add_argument("--bandwidth", type=float, default=100.0,
                        help="shared-filesystem MB/s per worker")
    args = parser.parse_args()

    bench = json.loads((args.out / "bench_scale_depth.json").read_text())
    ws = args.out / "depth-local-1"
    report = json.loads((ws / "mvs_report.json").read_text())
    width, height = report["size"]
    scale = TARGET_SIZE[0] * TARGET_SIZE[1] / (width * height)
    masks = args.out / "scene" / "gt" / "masks"
    tasks = depth_tasks(ws, masks if masks.is_dir() else None)
    n = len(tasks)
    per_view = statistics.median(t["seconds"] for t in tasks)
    read = statistics.median(t["read_bytes"] for t in tasks)
    written = statistics.median(t["written_bytes"] for t in tasks)
    stage, wall = bench["stage_median_s"], bench["median_s"]
    per_view_overhead = max(0.0, (stage["dask-1"] - stage["local-1"]) / n)
    fixed = max(0.0, (wall["dask-1"] - stage["dask-1"]) - (wall["local-1"] - stage["local-1"]))

    fused = ws / "bench_fused.ply"
    colmask("fuse", str(ws), "-o", str(fused), "--masks", str(masks), "--overwrite")
    fuse_s = json.loads((ws / "fuse_report.json").read_text())["seconds"]["total"]
    mask_s = mask_overhead = None
    if args.masks_run is not None:
        m = json.loads((args.masks_run / "bench_scale_masks.json").read_text())
        inside = m["stage_median_s"]
        mask_s = inside["local-1"] / m["frames"]
        mask_overhead = max(0.0, inside["dask-2"] / (inside["local-1"] / 2) - 1)

    frames = TARGET_FRAMES
    view_s = per_view * scale
    io_s = (read + written) * scale / (args.bandwidth * 1e6)
    sfm = args.sfm_s_per_frame * scale * frames
    fusion = fuse_s * scale * frames / n
    rows = []
    for w in args.workers:
        waves = math.ceil(frames / w)
        dask = w > 1  # one worker: the local default
        depth = waves * (view_s + io_s + (per_view_overhead if dask else 0.0)) + dask * fixed
        masking = None if mask_s is None else (
            math.ceil(frames / w) * mask_s * (1 + (mask_overhead if dask else 0.0)))
        total = sfm + depth + fusion + (masking or 0.0)
        rows.append({"workers": w, "sfm_s": round(sfm), "masks_s": masking and round(masking),
                     "depth_s": round(depth), "fusion_s": round(fusion),
                     "total_h": round(total / 3600, 2),
                     "depth_share": round(depth / total, 3)})
    model = {
        "measured": {
            "size": [width, height], "views": n, "preset": bench["preset"],
            "depth_s_per_view": round(per_view, 2),
            "read_mb_per_view": round(read / 1e6, 2),
            "written_mb_per_view": round(written / 1e6, 2),
            "dask_s_per_view": round(per_view_overhead, 3), "dask_fixed_s": round(fixed, 1),
            "fusion_s": round(fuse_s, 1), "masks_s_per_frame": mask_s and round(mask_s, 3),
            "masks_dask_overhead": mask_overhead and round(mask_overhead, 3),
        },
        "assumed": {"pixel_scale": round(scale, 2), "sfm_s_per_frame": args.sfm_s_per_frame,
                    "bandwidth_mb_s": args.bandwidth, "frames": frames,
                    "size": list(TARGET_SIZE)},
        "moved_gb": round(frames * (read + written) * scale / 1e9, 1),
        "projection": rows,
    }
    print(json.dumps(model, indent=2))
    (args.out / "scale_model.json").write_text(json.dumps(model, indent=2))
    print(f"\n{'workers':>8} {'SfM s':>8} {'masks s':>8} {'depth s':>8} {'fusion s':>9} "
          f"{'total h':>8} {'depth %':>8}")
    for r in rows:
        print(f"{r['workers']:>8} {r['sfm_s']:>8} {r['masks_s'] or '-':>8} {r['depth_s']:>8} "
              f"{r['fusion_s']:>9} {r['total_h']:>8} {100 * r['depth_share']:>7.0f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
