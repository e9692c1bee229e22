"""``colmask filter-depth DENSE --masks DIR -o OUT [--format colmap|openmvs]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import HelpFormatter, add_options, add_output, parse_options
from colmask.io.mask_files import FORMATS


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "filter-depth", help="apply masks to existing COLMAP or OpenMVS depth maps",
        description="Zero the depth, normal (and OpenMVS confidence) values of masked pixels "
        "in depth maps another MVS made, write the copies under OUT, and write the masks its "
        "fusion needs (COLMAP: OUT/masks for --StereoFusion.mask_path, at depth-map size; "
        "OpenMVS: OUT/masks/<basename>.mask.png for DensifyPointCloud --mask-path OUT/masks "
        "--ignore-mask-label 0 --geometric-iters 0). Masks: undistorted frame, COLMAP naming, "
        "0 = invalid.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "dense", type=Path,
        help="colmap: undistorted workspace (images/, sparse/, stereo/); "
        "openmvs: folder holding depth*.dmap",
    )
    parser.add_argument("--masks", type=Path, required=True, help="validity masks, 0 = invalid")
    add_output(parser, help="output folder (a fusion-ready workspace for --format colmap)")
    parser.add_argument(
        "--format", default="colmap", metavar="NAME",
        help=f"depth-map format: the depth filter of that name ({', '.join(FORMATS)}, or a "
        "plugin's: colmask plugins)",
    )
    parser.add_argument(
        "--in-place", action="store_true",
        help="overwrite the maps in DENSE; OUT then gets only the masks and the report",
    )
    add_options(parser, "the depth filter (--format)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.dense.depth_filters import filter_depth

    out = filter_depth(
        args.dense, args.masks, args.out, fmt=args.format, in_place=args.in_place,
        overwrite=args.overwrite, options=parse_options(args.option),
    )
    print(out)
    return 0
