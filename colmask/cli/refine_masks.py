"""``colmask refine-masks MASKS --images IMAGES --model SPARSE -o OUT``: pose-aware refinement."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_output


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "refine-masks", help="free masked pixels that a first SfM's points show to be scene",
        description="After a first SfM with the masks, every 3D point of the sparse model "
        "is projected into the images where its pixel is masked. Where the pixel looks like "
        "the point's observation in the nearest frame (patch NCC), the mask hid the scene "
        "and the pixel is freed; where it does not, something stands in front: the occluder "
        "stays. Masks only lose pixels (docs/masks.md, 'Pose-aware refinement').",
    )
    parser.add_argument("masks", type=Path, help="mask folder (COLMAP naming, 0 = invalid)")
    parser.add_argument("--images", type=Path, required=True, help="the image folder")
    parser.add_argument("--model", type=Path, required=True,
                        help="sparse model made with these masks, e.g. WORK/sparse/0")
    add_output(parser, help="output mask folder")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.masks.refine import refine

    report = refine(args.masks, args.images, args.model, args.out, overwrite=args.overwrite)
    print(f"wrote {args.out}: {report['registered']}/{report['images']} images registered, "
          f"{report['mean_freed_ratio']:.2%} of the pixels freed on average; a second SfM "
          f"{'is' if report['changed'] else 'is not'} worth running")
    return 0
