"""``colmask eval masks PRED GT [--ignore MASK] [--json FILE]``: occluder-mask quality."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import HelpFormatter, add_json


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "masks", help="mask quality on the occluder class (mIoU, mDice, ...)",
        description="Compare predicted masks with ground-truth masks of the same names "
        "(COLMAP naming and polarity: 0 = occluder/invalid). Metrics are on the occluder "
        "class: per-image means mIoU, mDice, mPrecision, mRecall; micro_IoU from pooled "
        "counts; pixel_accuracy. Definitions, empty-mask cases included: "
        "colmask.evaluate.masks.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("pred", type=Path, help="folder of predicted masks")
    parser.add_argument("gt", type=Path, help="folder of ground-truth masks (every one is scored)")
    parser.add_argument(
        "--ignore", type=Path, help="a mask file whose 0 pixels are excluded from every image"
    )
    add_json(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.evaluate.masks import METRIC_KEYS, evaluate
    from colmask.files import write_json

    result = evaluate(args.pred, args.gt, ignore=args.ignore)
    for key in METRIC_KEYS:
        value = result[key]
        print(f"{key:15s} {value}" if key == "n_images" else f"{key:15s} {value:.4f}")
    if args.json is not None:
        write_json(args.json, result)
    return 0
