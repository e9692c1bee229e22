"""``colmask undistort-masks DENSE --masks MASKS --model SPARSE``: masks for a dense workspace."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_output


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "undistort-masks", help="undistort masks into a COLMAP dense workspace's frame",
        description="COLMAP's image_undistorter never undistorts masks. This warps every mask "
        "(distorted frame, COLMAP naming) with the same camera pair the undistorter used, so "
        "the result lines up with DENSE/images and works as StereoFusion.mask_path.",
    )
    parser.add_argument("dense", type=Path,
                        help="undistorted workspace (holds sparse/ with the undistorted cameras)")
    parser.add_argument("--masks", type=Path, required=True,
                        help="masks in the original (distorted) frame, 0 = invalid")
    parser.add_argument("--model", type=Path, required=True,
                        help="the distorted model the workspace came from, e.g. WORK/sparse/0")
    add_output(parser, help="output mask folder (default: DENSE/masks)", required=False)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.sparse.undistort import undistort_masks

    out = undistort_masks(args.dense, args.masks, args.model, out=args.out,
                          overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
