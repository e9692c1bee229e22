"""Dense-stage benchmark: quality in the paper's Table 5 layout and speed per image.

    python benchmarks/bench_mvs.py -o /tmp/bench_mvs --scene crane-easy --frames 20 \
        --presets fast --conditions none dense

Every condition gets its own undistorted workspace of the synthetic sequence,
built from the *true* model (gt/sparse), and its own ``colmask mvs`` /
``colmask fuse`` / ``colmask eval dense`` subprocess, so that each peak RSS
is that run's alone. Masks are the ground-truth masks, or with ``--masks DIR``
other masks of the same images (e.g. ``colmask masks`` output: the synthetic
camera has no distortion, so the undistorted frame is the original one); they
replace the dense-stage mask, the sparse-stage rows keep the clean range.

The poses are the true ones, so the sparse stage enters the dense stage
only through what its points decide: the depth range (and source ranking).
An unmasked SfM triangulates hook and cable points, which stretches the
range towards the camera; a masked one does not. The rows emulate that:
without the sparse-stage mask the range is ``--wide-range`` (default 2-50 m:
camera to below the ground), with it the range comes from the clean true
points3D. The load average is recorded beside every timing, because the
machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

#: name -> (Table 5 row, sparse-stage mask, dense-stage mask)
CONDITIONS = {
    "none": ("No mask", False, False),
    "sparse": ("Sparse-stage mask only", True, False),
    "dense": ("Dense-stage mask only", False, True),
    "full": ("Full method", True, True),
}


def workspace(seq: Path, out: Path, first: int | None = None) -> Path:
    """Undistorted workspace of the sequence; ``first``: only its first N frames (consecutive,
    at the sequence's own frame spacing, unlike a shorter synthetic sequence)."""
    import pycolmap

    names = sorted(p.name for p in (seq / "images").iterdir())[:first] if first else []
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "sparse").is_dir():
        pycolmap.undistort_images(
            str(out), str(seq / "gt" / "sparse"), str(seq / "images"), image_names=names
        )
        if names:  # the undistorter copies the whole model: keep the chosen frames registered
            rec = pycolmap.Reconstruction(str(out / "sparse"))
            keep = set(names)
            for image_id in list(rec.reg_image_ids()):
                image = rec.image(image_id)
                if image.name not in keep:
                    rec.deregister_frame(image.frame_id)
            rec.write(str(out / "sparse"))
    return out


def colmask(*args: str) -> float:
    start = time.perf_counter()
    env = dict(os.environ, COLMASK_PROGRESS="0")
    subprocess.run([sys.executable, "-m", "colmask", *args], check=True, env=env)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--scene", default="crane-easy")
    parser.add_argument("--frames", type=int, help="frames of the sequence (default: preset's)")
    parser.add_argument("--size", help="WxH, default: the preset's")
    parser.add_argument("--presets", nargs="+", default=["fast"])
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    parser.add_argument("--threads", help="colmask mvs --threads (default: the backend's)")
    parser.add_argument("--jobs", help="colmask mvs --jobs (default: the backend's)")
    parser.add_argument("--device", help="colmask mvs --device (default its own: cpu)")
    parser.add_argument("--no-quality", action="store_true", help="speed only: skip fuse/eval")
    parser.add_argument("--compile", action="store_true", help="colmask mvs --compile")
    parser.add_argument("--kernel", choices=("auto", "native", "torch"),
                        help="colmask mvs --kernel (default its own: auto)")
    parser.add_argument(
        "--wide-range",
        nargs=2,
        default=["2", "50"],
        metavar=("MIN", "MAX"),
        help="m, depth range standing in for an unmasked sparse model",
    )
    parser.add_argument("--masks", type=Path, help="dense-stage masks (default: gt/masks)")
    parser.add_argument("--reuse", action="store_true", help="keep finished condition folders")
    parser.add_argument(
        "--reuse-depth", action="store_true",
        help="keep finished conditions' depth maps and MVS timings; fuse and evaluate again",
    )
    parser.add_argument("--first", type=int, help="use only the first N frames of the sequence")
    parser.add_argument("--seed", type=int, default=0,
                        help="PatchMatch base seed (colmask mvs --seed): the run-to-run spread")
    parser.add_argument("--mask-margin", help="colmask mvs / fuse --mask-margin (default theirs)")
    parser.add_argument("--normal-smoothing",
                        help="colmask mvs --normal-smoothing (default its own; 0 = off)")
    args = parser.parse_args()

    from colmask.synth import generate

    size = tuple(int(v) for v in args.size.split("x")) if args.size else None
    tag = f"{args.scene}-{args.frames or 'all'}-{args.size or 'native'}"
    if args.first:
        tag += f"-first{args.first}"
    seq = args.out / tag.split("-first")[0] / "sequence"
    if not (seq / "gt" / "meta.json").is_file():
        generate(seq, preset=args.scene, seed=0, frames=args.frames, size=size, overwrite=True)
    results = []
    for preset in args.presets:
        for cond in args.conditions:
            label, sparse_mask, dense_mask = CONDITIONS[cond]
            suffix = f"-masks-{args.masks.name}" if args.masks else ""
            suffix += f"-seed{args.seed}" if args.seed else ""
            suffix += f"-margin{args.mask_margin}" if args.mask_margin is not None else ""
            if args.normal_smoothing is not None:
                suffix += f"-normals{args.normal_smoothing}"
            suffix += f"-{args.kernel}" if args.kernel else ""
            suffix += f"-{args.device}" if args.device else ""
            ws = args.out / tag / f"{preset}-{cond}{suffix}"
            done = ws / "row.json"
            if args.reuse and done.is_file():
                results.append(json.loads(done.read_text()))
                print(done.read_text(), flush=True)
                continue
            mask_dir = args.masks or seq / "gt" / "masks"
            masks = ["--masks", str(mask_dir)] if dense_mask else []
            if dense_mask and args.mask_margin is not None:
                masks += ["--mask-margin", args.mask_margin]
            if args.reuse_depth and done.is_file():
                row = json.loads(done.read_text())
            else:
                row = run_mvs(args, seq, ws, preset, label, masks, sparse_mask, dense_mask)
            row["masks"] = (args.masks.name if args.masks else "gt") if dense_mask else "-"
            if not args.no_quality:
                row.update(quality(seq, ws, masks))
            results.append(row)
            done.write_text(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
    (args.out / tag / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print_table(results)
    return 0


def run_mvs(args, seq: Path, ws: Path, preset: str, label: str, masks: list[str],
            sparse_mask: bool, dense_mask: bool) -> dict:
    """A fresh workspace, ``colmask mvs`` on it; the row's speed and memory columns."""
    if ws.exists():
        shutil.rmtree(ws)
    workspace(seq, ws, args.first)
    rng = [] if sparse_mask else ["--depth-range", *args.wide_range]
    load0 = os.getloadavg()[0]
    cpu0 = os.times()
    mvs_s = colmask(
        "mvs", str(ws), "--preset", preset, *masks, *rng,
        *(["--threads", args.threads] if args.threads else []),
        *(["--jobs", args.jobs] if args.jobs else []),
        *(["--compile"] if args.compile else []),
        *(["--kernel", args.kernel] if args.kernel else []),
        *(["--device", args.device] if args.device else []),
        *(["--seed", str(args.seed)] if args.seed else []),
        *(["--normal-smoothing", args.normal_smoothing] if args.normal_smoothing is not None
          else []),
    )
    cpu1 = os.times()
    mvs = json.loads((ws / "mvs_report.json").read_text())
    cpu_s = (cpu1.children_user + cpu1.children_system
             - cpu0.children_user - cpu0.children_system)
    return {
        "scene": args.scene,
        "size": mvs["size"],
        "images": mvs["images"],
        "preset": preset,
        "condition": label,
        "threads": mvs.get("threads"),
        "jobs": mvs.get("jobs", 1),
        "compile": args.compile,
        "seed": args.seed,
        "mask_margin": mvs.get("mask_margin"),
        "normal_smoothing": mvs.get("options", {}).get("normal_smoothing", 0),
        "kernel": mvs.get("kernel", "torch"),
        "device": mvs.get("device", "cpu"),
        "mvs_wall_s": round(mvs_s, 1),
        "mvs_cpu_s": round(cpu_s, 1),
        "mvs_s_per_image": round(mvs_s / mvs["images"], 2),
        "mvs_cpu_s_per_image": round(cpu_s / mvs["images"], 2),
        "mvs_peak_rss_mib": mvs["peak_rss_mib"],
        "mvs_gpu_peak_mib": mvs.get("gpu_peak_mib"),
        # the depth stage alone, from the report: no process start-up or model loading
        "mvs_report_s_per_image": mvs["seconds_per_image"],
        "depth_points": mvs["points"],
        "load_avg_start": round(load0, 2),
        "load_avg_end": round(os.getloadavg()[0], 2),
    }


def quality(seq: Path, ws: Path, masks: list[str]) -> dict:
    """``colmask fuse`` and ``colmask eval dense`` (with the GT masks for the points fused
    from occluder pixels); the row's quality columns."""
    cloud = ws / "fused.ply"
    fuse_s = colmask("fuse", str(ws), "-o", str(cloud), *masks, "--overwrite")
    fuse = json.loads((ws / "fuse_report.json").read_text())
    colmask(
        "eval", "dense", str(cloud), str(seq / "gt" / "scene.ply"),
        "--occluder", str(seq / "gt" / "occluder.ply"), "--masks", str(seq / "gt" / "masks"),
        "--json", str(ws / "eval_dense.json"),
    )
    ev = json.loads((ws / "eval_dense.json").read_text())
    mid = str(ev["middle_tolerance"])
    return {
        "fuse_wall_s": round(fuse_s, 1),
        "fused_points": fuse["points"],
        "fuse_peak_rss_mib": fuse["peak_rss_mib"],
        "middle_tolerance_m": ev["middle_tolerance"],
        "accuracy": round(ev["accuracy"][mid], 4),
        "completeness": round(ev["completeness"][mid], 4),
        "f1": round(ev["f1"][mid], 4),
        "f1_all": {k: round(v, 4) for k, v in ev["f1"].items()},
        "occluder_floaters": ev["occluder_floaters"],
        "occluder_pixel_points": ev["occluder_pixel_points"],
        "occluder_pixel_floaters": ev["occluder_pixel_floaters"],
        "far_points": ev["far_points"],
    }


def print_table(results: list[dict]) -> None:
    print(
        "\n| preset | condition | dense masks | images | device | s/image (wall) | "
        "depth s/image | CPU s/image | peak RSS MiB | GPU peak MiB | points | acc | comp | F1 | "
        "occluder floaters (distance) | occluder-pixel points / floaters | far points | load |"
    )
    print("|" + " --- |" * 18)
    for r in results:
        print(
            f"| {r['preset']} | {r['condition']} | {r.get('masks', 'gt')} | {r['images']} | "
            f"{r.get('device', 'cpu')} | {r['mvs_s_per_image']} | "
            f"{r.get('mvs_report_s_per_image', '-')} | {r['mvs_cpu_s_per_image']} | "
            f"{r['mvs_peak_rss_mib']} | {r.get('mvs_gpu_peak_mib') or '-'} | "
            f"{r.get('fused_points', '-')} | {r.get('accuracy', '-')} | "
            f"{r.get('completeness', '-')} | {r.get('f1', '-')} | "
            f"{r.get('occluder_floaters', '-')} | {r.get('occluder_pixel_points', '-')} / "
            f"{r.get('occluder_pixel_floaters', '-')} | {r.get('far_points', '-')} | "
            f"{r['load_avg_start']}-{r['load_avg_end']} |"
        )

if __name__ == "__main__":
    sys.exit(main())
