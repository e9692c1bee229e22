"""``colmask fuse DENSE -o CLOUD.ply [--masks DIR]``: mask-consistent depth-map fusion."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import (
    HelpFormatter,
    add_dynamic,
    add_mask_margin,
    add_options,
    add_output,
    add_preset,
    parse_options,
)
from colmask.errors import ColmaskError


def add_parser(subparsers) -> None:
    from colmask.dense.fusion import PRESETS

    parser = subparsers.add_parser(
        "fuse",
        help="fuse depth maps into a point cloud (mask-consistent)",
        description="Fuse DENSE/stereo depth and normal maps into a PLY (xyz, normal, rgb). A "
        "source view supports a point only through a mask-valid pixel and when reprojection, "
        "relative depth and normal angle agree; APD-MVS's dynamic-consistency test on top "
        "(default: Table A1's thresholds where many views agree, relaxed ones where few "
        "do; --preset paper: Table A1's always). Writes fuse_report.json beside the PLY.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("dense", type=Path, help="workspace with stereo/depth_maps, normal_maps")
    add_output(parser, help="output PLY")
    parser.add_argument(
        "--masks", type=Path, help="validity masks in the undistorted frame, COLMAP naming"
    )
    add_preset(parser, PRESETS, default="default")
    parser.add_argument("--max-reproj-error", type=float, help="px (default 2)")
    parser.add_argument("--max-depth-error", type=float, help="relative (default 0.01)")
    parser.add_argument("--max-normal-error", type=float, help="deg (default 10)")
    parser.add_argument("--min-consistent", type=int, help="supporting source views (default 1)")
    parser.add_argument("--input-type", choices=("geometric", "photometric"), help="maps to fuse")
    add_mask_margin(parser)
    parser.add_argument(
        "--near-occluder", type=float, metavar="PX",
        help="points fused from within PX (at a 640 px longest side, scaled) of an occluder "
        "of --masks need --near-occluder-consistent sources (default 16; 0 = off: more "
        "completeness near occluders, more floaters; docs/dense.md)",
    )
    parser.add_argument("--near-occluder-consistent", type=int, help="default 2")
    add_dynamic(parser, "dynamic")
    parser.add_argument(
        "--average", action=argparse.BooleanOptionalAction, default=None,
        help="each point and normal: the mean over its reference and supporting source pixels "
        "(ACMM; default, except --preset paper), or with --no-average the reference pixel's own "
        "(APD-MVS); docs/dense.md, \"Averaged points\"",
    )
    add_options(parser, "fusion (any FusionOptions field, e.g. num_sources=6)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.dense.fusion import PRESETS, FusionOptions, fuse
    from colmask.files import output_lock
    from colmask.plugins import build_options

    if args.near_occluder and args.masks is None:
        raise ColmaskError("--near-occluder needs --masks: it measures from their occluders")
    changes = {
        "max_reproj_error": args.max_reproj_error,
        "max_depth_error": args.max_depth_error,
        "max_normal_error_deg": args.max_normal_error,
        "min_consistent": args.min_consistent,
        "input_type": args.input_type,
        "near_occluder": args.near_occluder,
        "near_occluder_consistent": args.near_occluder_consistent,
        "average": args.average,
        "dynamic": args.dynamic,
    }
    changes = {k: v for k, v in changes.items() if v is not None}
    options = build_options(FusionOptions, {**changes, **parse_options(args.option)}, "fuse",
                            base=PRESETS[args.preset])
    with output_lock(args.out):
        out = fuse(
            args.dense, args.out, masks_dir=args.masks, options=options, overwrite=args.overwrite,
            mask_margin=args.mask_margin,
        )
    print(f"fused cloud {out}; report {Path(out).parent / 'fuse_report.json'}")
    return 0
