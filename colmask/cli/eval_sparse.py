"""``colmask eval sparse MODEL GT_MODEL [--json FILE]``: registration and pose errors."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_json


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "sparse", help="registration and camera pose errors after Sim(3) alignment",
        description="Match images by name, align MODEL to GT_MODEL by a robust Sim(3) on "
        "camera centres, and report the fraction of ground-truth images registered, rotation "
        "errors (deg) and camera-centre errors, absolute and relative to the scene extent. "
        "Definitions: colmask.evaluate.sparse.",
    )
    parser.add_argument("model", type=Path, help="COLMAP model folder (e.g. WORK/sparse/0)")
    parser.add_argument("gt_model", type=Path, help="ground-truth COLMAP model folder")
    add_json(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.evaluate.sparse import evaluate
    from colmask.files import write_json

    result = evaluate(args.model, args.gt_model)
    print(f"registered          {result['registered_images']}/{result['gt_images']} "
          f"({result['fraction_registered']:.4f})")
    print(f"scene extent        {result['scene_extent']:.4f}")
    if result["aligned"]:
        rot, rel = result["rotation_error_deg"], result["center_error_rel"]
        print(f"rotation error deg  median {rot['median']:.4f}  max {rot['max']:.4f}")
        print(f"centre error / ext  median {rel['median']:.5f}  max {rel['max']:.5f}")
    else:
        print("fewer than 3 registered images: no alignment")
    if args.json is not None:
        write_json(args.json, result)
    return 0
