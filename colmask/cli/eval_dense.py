"""``colmask eval dense CLOUD.ply GT.ply [--occluder OCC.ply] [--masks DIR] [--tolerances ...]
[--json FILE]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import HelpFormatter, add_json


def add_parser(subparsers) -> None:
    from colmask.evaluate.dense import DEFAULT_TOLERANCES

    parser = subparsers.add_parser(
        "dense",
        help="dense-cloud accuracy, completeness, F1 and occluder floaters",
        description="ETH3D-style accuracy (cloud points within a tolerance of the ground "
        "truth), completeness (ground-truth points within it of the cloud) and F1 per "
        "tolerance, in metres; with --occluder, the number of fused points on the occluders "
        "(within the middle tolerance of them, farther from the scene) and far from any "
        "true surface; with --masks (ground-truth masks), the points fused from masked "
        "pixels and those of them off the surface, read from the reference pixels colmask "
        "fuse writes beside the cloud (CLOUD.ref.npz). Definitions: colmask.evaluate.dense.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("cloud", type=Path, help="fused point cloud (PLY)")
    parser.add_argument("gt", type=Path, help="ground-truth surface sample, e.g. gt/scene.ply")
    parser.add_argument("--occluder", type=Path, help="occluder sample, e.g. gt/occluder.ply")
    parser.add_argument("--masks", type=Path, help="ground-truth masks, e.g. gt/masks")
    parser.add_argument(
        "--tolerances",
        type=float,
        nargs="+",
        default=list(DEFAULT_TOLERANCES),
        metavar="M",
        help="distance tolerances in metres",
    )
    add_json(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.evaluate.dense import evaluate
    from colmask.files import write_json

    result = evaluate(args.cloud, args.gt, args.occluder, args.tolerances, args.masks)
    print(f"points {result['points']}  gt_points {result['gt_points']}")
    print(f"{'tolerance_m':>12s} {'accuracy':>9s} {'complete':>9s} {'f1':>7s}")
    for row in result["per_tolerance"]:
        print(
            f"{row['tolerance']:12.3f} {row['accuracy']:9.4f} {row['completeness']:9.4f} "
            f"{row['f1']:7.4f}"
        )
    if result["occluder_floaters"] is not None:
        print(f"occluder_floaters {result['occluder_floaters']}")
    print(f"far_points {result['far_points']}")
    if "occluder_pixel_points" in result:
        print(f"occluder_pixel_points {result['occluder_pixel_points']}")
        print(f"occluder_pixel_floaters {result['occluder_pixel_floaters']}")
    if args.json is not None:
        write_json(args.json, result)
    return 0
