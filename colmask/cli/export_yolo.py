"""``colmask export-yolo MASKS IMAGES -o DATASET``: masks as a YOLO detection dataset."""

from __future__ import annotations

from pathlib import Path

from colmask.cli.common import add_output, add_preset


def add_parser(subparsers) -> None:
    from colmask.io.yolo_dataset import PRESETS

    parser = subparsers.add_parser(
        "export-yolo",
        help="write colmask masks as a YOLO detection dataset (to train a detector)",
        description="Boxes from the occluder components of each mask (border excluded), a "
        "seeded train/val split, copies of the images and an Ultralytics data.yaml. "
        "Needs no Ultralytics.",
    )
    parser.add_argument("masks", type=Path, help="mask folder (COLMAP naming, 0 = invalid)")
    parser.add_argument("images", type=Path, help="the image folder the masks belong to")
    add_output(parser, help="dataset folder to write")
    add_preset(parser, PRESETS)
    parser.add_argument("--val-fraction", type=float, help="share of images for val (0.15)")
    parser.add_argument("--seed", type=int, help="split seed (42, as in the paper)")
    parser.add_argument("--class-name", help="name of the single class (hook)")
    parser.add_argument("--min-box-area", type=int, help="drop components below this many px")
    parser.add_argument(
        "--skip-missing", action="store_true", default=None,
        help="use only the images that have a mask instead of refusing",
    )
    parser.set_defaults(func=run)


def run(args) -> int:
    from dataclasses import replace

    from colmask.io.yolo_dataset import PRESETS, export

    overrides = {
        "val_fraction": args.val_fraction, "seed": args.seed, "class_name": args.class_name,
        "min_box_area": args.min_box_area, "skip_missing": args.skip_missing,
    }
    options = replace(PRESETS[args.preset], **{k: v for k, v in overrides.items() if v is not None})
    data_yaml = export(args.masks, args.images, args.out, options=options, overwrite=args.overwrite)
    print(data_yaml)
    return 0
