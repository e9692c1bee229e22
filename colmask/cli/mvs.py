"""``colmask mvs DENSE [--masks DIR] [--backend NAME] [--preset NAME] [--device cpu/cuda]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.batch import add_scheduler
from colmask.cli.common import (
    HelpFormatter,
    add_mask_margin,
    add_options,
    add_overwrite,
    add_preset,
    parse_options,
)


def add_parser(subparsers) -> None:
    from colmask.dense.patchmatch.options import KERNELS, PRESETS

    parser = subparsers.add_parser(
        "mvs",
        help="depth and normal maps of an undistorted workspace (mask-constrained)",
        description="Dense depth and normal maps for every image of a COLMAP undistorted "
        "workspace (images/, sparse/), written to DENSE/stereo/depth_maps/<name>.geometric.bin "
        "and normal_maps/ in COLMAP's format, with DENSE/mvs_report.json. With --masks, "
        "mask-invalid pixels get no depth and mask-invalid projections do not count. Images "
        "whose maps are complete are skipped on a rerun unless --overwrite.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("dense", type=Path, help="undistorted workspace (images/, sparse/)")
    parser.add_argument(
        "--masks",
        type=Path,
        help="validity masks in the undistorted frame, COLMAP naming (0 = invalid)",
    )
    parser.add_argument("--backend", default="patchmatch", help="MVS backend (colmask plugins)")
    add_preset(parser, PRESETS, default="default")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        help="depth range in metres, instead of the sparse points' range",
    )
    parser.add_argument(
        "--jobs", type=int,
        help="views matched at once: job processes on the CPU, threads on CUDA (default on the "
        "CPU: one per core, at most 4, each on 1 torch thread; 1 on CUDA, with --compile or on "
        "a busy machine)",
    )
    parser.add_argument(
        "--threads", type=int,
        help="torch CPU threads per job (default: 1 with several jobs, else torch's own)",
    )
    parser.add_argument(
        "--compile", action="store_true",
        help="torch.compile the matching cost: a few %% faster on the CPU (docs/dense.md); "
        "needs a C++ compiler, and the first run compiles for about 30 s (later runs reuse "
        "torch's cache)",
    )
    parser.add_argument(
        "--kernel", choices=KERNELS,
        help="the matching cost's implementation: 'native' is C loops built on first use with "
        "the system C compiler (CPU only; with AVX2 about 4 times faster in paper), 'torch' "
        "the PyTorch code (CPU and CUDA); 'auto' takes native on a CPU where it builds with "
        "AVX2 (default: auto; docs/dense.md, 'The native kernel')",
    )
    parser.add_argument(
        "--seed", type=int,
        help="base of the per-image random seeds (default 0; image i is seeded by SEED and i): "
        "a run with another seed shows the run-to-run spread of the results",
    )
    parser.add_argument(
        "--normal-smoothing", type=int, metavar="PX",
        help="radius in px at the matching scale over which each written normal is averaged "
        "with its depth-similar neighbours (default 4; 0 = each plane's own normal; "
        "docs/dense.md, 'Smoothed normals')",
    )
    add_mask_margin(parser)
    add_scheduler(parser, what="the depth maps' tasks (batches of reference views)")
    add_options(parser, "the MVS backend (e.g. apd-mvs: apd_binary=PATH; openmvs: "
                "openmvs_bin=DIR)")
    add_overwrite(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from colmask.dense import run as run_mvs
    from colmask.files import output_lock

    with output_lock(args.dense):
        stereo = run_mvs(
            args.dense,
            args.masks,
            backend=args.backend,
            preset=args.preset,
            device=args.device,
            overwrite=args.overwrite,
            depth_range=args.depth_range,
            threads=args.threads,
            jobs=args.jobs,
            compile=args.compile,
            seed=args.seed,
            mask_margin=args.mask_margin,
            normal_smoothing=args.normal_smoothing,
            kernel=args.kernel,
            scheduler=args.scheduler,
            options=parse_options(args.option),
        )
    report_path = Path(args.dense) / "mvs_report.json"
    if report_path.is_file():
        report = json.loads(report_path.read_text())
        skipped = report.get("skipped", [])
        print(
            f"{report.get('images', '?')} depth maps in {stereo}; "
            f"{len(skipped)} image(s) skipped; report {report_path}"
        )
        for entry in skipped:
            print(f"  skipped {entry['name']}: {entry['reason']}")
    else:
        print(f"depth maps in {stereo}")
    return 0
