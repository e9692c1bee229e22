"""``colmask run IMAGES -o WORK``: masks + sfm + mvs + fuse + report."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.batch import add_scheduler
from colmask.cli.common import (
    add_dynamic,
    add_mask_margin,
    add_options,
    add_output,
    parse_options,
)
from colmask.cli.masks import PRESET_HELP, add_segmenter_args, segmenter_options


def add_run_args(parser: argparse.ArgumentParser) -> None:
    """Pipeline settings shared by ``run`` and ``compare``."""
    parser.add_argument("--sfm-preset", default="paper", help="COLMAP settings (default: paper)")
    parser.add_argument(
        "--mvs-preset", default="default",
        help="PatchMatch settings: default, paper (Table A1) or fast (default: default)"
    )
    parser.add_argument("--backend", default="patchmatch", help="MVS backend (default: patchmatch)")
    parser.add_argument(
        "--mvs-device", default="cpu",
        help="cpu, cuda or cuda:N, for the MVS backend (default: cpu; --device is the "
        "segmenter's)",
    )
    add_options(parser, "the MVS backend (--backend)", flag="--mvs-option")
    parser.add_argument("--camera-model", help="COLMAP camera model, e.g. PINHOLE")
    parser.add_argument("--camera-params", help="known intrinsics, e.g. fx,fy,cx,cy")
    add_mask_margin(parser)
    add_dynamic(parser, "fuse_dynamic")
    parser.add_argument(
        "--average", dest="fuse_average", action=argparse.BooleanOptionalAction, default=True,
        help="fused points averaged over their supporting pixels (colmask fuse --average; "
        "default), or --no-average: each reference pixel's own (APD-MVS)",
    )


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "run", help="the whole job: masks, masked SfM, masked MVS, fusion, report",
        description="Masks, mask-constrained SfM, masked PatchMatch MVS and mask-consistent "
        "fusion, with WORK/report.md. Every option is checked before any work. Rerunning "
        "resumes after the last finished stage; a stage recorded with other options is redone "
        "where that is cheap (masks, fusion) and refused where it would throw away hours "
        "(SfM, depth maps). One process per WORK at a time.",
    )
    parser.add_argument("images", type=Path, help="image folder (name order = temporal order)")
    add_output(parser, help="work folder")
    add_segmenter_args(parser)
    parser.add_argument("--preset", default="paper", help=f"mask preset ({PRESET_HELP})")
    add_run_args(parser)
    parser.add_argument("--no-sparse-masks", action="store_true", help="SfM without masks")
    parser.add_argument("--no-dense-masks", action="store_true", help="MVS/fusion without masks")
    parser.add_argument(
        "--refine-masks", action="store_true",
        help="after a first SfM, free the masked pixels its points show to be scene "
        "(colmask refine-masks), and run SfM again when that changed the masks",
    )
    add_scheduler(parser, what="the masks and depth maps")
    parser.set_defaults(func=run)


def run_options(args: argparse.Namespace, **overrides):
    from colmask.pipeline.state import RunOptions

    settings = dict(
        segmenter=args.segmenter, segmenter_options=segmenter_options(args),
        mask_preset=args.preset, sfm_preset=args.sfm_preset, mvs_preset=args.mvs_preset,
        backend=args.backend, device=args.mvs_device,
        backend_options=parse_options(args.mvs_option, "--mvs-option") or None,
        camera_model=args.camera_model,
        camera_params=args.camera_params, mask_margin=args.mask_margin,
        fuse_dynamic=args.fuse_dynamic, fuse_average=args.fuse_average,
    )
    settings.update(overrides)
    return RunOptions(**settings)


def run(args: argparse.Namespace) -> int:
    from colmask.pipeline import runner as pipeline
    from colmask.reports import run_report

    options = run_options(
        args, sparse_masks=not args.no_sparse_masks, dense_masks=not args.no_dense_masks,
        refine_masks=args.refine_masks, scheduler=args.scheduler,
    )
    work = pipeline.run(args.images, args.out, options, overwrite=args.overwrite)
    print(run_report.write(work, args.images))
    return 0
