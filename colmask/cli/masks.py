"""``colmask masks IMAGES -o MASKS``."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.batch import add_scheduler
from colmask.cli.common import add_options, add_output, parse_options
from colmask.errors import ColmaskError
from colmask.io.mask_files import FORMATS

#: the mask preset, as ``masks`` and ``run`` describe it
PRESET_HELP = "default: paper; geometry segmenters: paper, fast, or rig for a crane hook's swing"


def add_segmenter_args(parser: argparse.ArgumentParser) -> None:
    """The segmenter choice and its options, shared by ``masks``, ``run`` and ``compare``."""
    parser.add_argument(
        "--segmenter", default="geometry",
        help="segmenter name (default: geometry; `colmask plugins` lists the installed ones)",
    )
    parser.add_argument(
        "--masks-from", type=Path,
        help="for --segmenter folder: masks in COLMAP naming, 0 = invalid",
    )
    parser.add_argument("--device", help="cpu or cuda, for segmenters that run a model")
    parser.add_argument(
        "--checkpoint", type=Path, help="local model checkpoint, for learned segmenters"
    )
    add_options(parser, "the segmenter")


def segmenter_options(args: argparse.Namespace) -> dict[str, object]:
    """The segmenter flags and ``--option`` pairs: one dict for ``plugins.create``."""
    return {
        "masks_from": args.masks_from,
        "device": args.device,
        "checkpoint": args.checkpoint,
        **parse_options(args.option),
    }


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "masks", help="occluder masks for an image folder, in COLMAP naming and polarity",
        description="Write a validity mask (0 = occluder/border, 255 = valid) for every image, "
        "plus camera_mask.png, prompts.json and masks_report.json.",
    )
    parser.add_argument("images", type=Path, help="image folder (name order = temporal order)")
    add_output(parser, help="output mask folder")
    add_segmenter_args(parser)
    parser.add_argument("--preset", default="paper", help=f"parameter preset ({PRESET_HELP})")
    parser.add_argument(
        "--format", default="colmap", metavar="F",
        help="colmap: <image name>.png (default); openmvs: <basename>.mask.png, label 0 = ignore; "
        "any other export-masks format (odm, nerfstudio, instant-ngp, gsplat-alpha, metashape, "
        "realitycapture, meshroom): MASKS in COLMAP naming, plus that export in --export-out",
    )
    parser.add_argument(
        "--export-out", type=Path,
        help="where a --format other than colmap/openmvs writes its export (default: "
        "MASKS-<format> beside MASKS; for nerfstudio: the folder holding transforms.json)",
    )
    parser.add_argument(
        "--soft", action="store_true",
        help="also write MASKS/soft/<mask name>: 8-bit validity probability, 255 = surely "
        "valid, 0 = surely occluder or border (docs/masks.md, 'Soft masks')",
    )
    parser.add_argument(
        "--border-threshold", type=int, default=10,
        help="border pixels have max(R,G,B) <= this in every frame (default: 10, Table A1)",
    )
    add_scheduler(parser, what="the masks, in windows of frames,")
    parser.add_argument(
        "--window", type=int, metavar="N",
        help="with --scheduler: core frames per task (default: about 4 tasks per worker, "
        "at least 4 x the segmenter's halo; docs/scale-out.md)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.executors import resolve
    from colmask.files import output_lock
    from colmask.io.exports import export, get_format, preflight
    from colmask.masks.generate import generate

    # a bad --scheduler, or no Dask: one line before any work
    if resolve(args.scheduler) is None and args.window is not None:
        raise ColmaskError("--window is the frames per task of --scheduler; give both")
    get_format(args.format)  # an unknown format is refused before any work
    native = args.format in FORMATS  # the mask stage's own namings
    export_out = None
    if not native:
        if args.format == "nerfstudio" and args.export_out is None:
            raise ColmaskError("--format nerfstudio needs --export-out, the nerfstudio data "
                               "folder that holds transforms.json")
        export_out = args.export_out or args.out.with_name(f"{args.out.name}-{args.format}")
    elif args.export_out is not None:
        raise ColmaskError(f"--export-out is for export formats; --format {args.format} "
                           "writes MASKS itself")
    if export_out is not None:
        preflight(export_out, args.format, overwrite=args.overwrite)
    with output_lock(args.out):
        out = generate(
            args.images, args.out, segmenter=args.segmenter,
            segmenter_options=segmenter_options(args), preset=args.preset,
            fmt=args.format if native else "colmap",
            overwrite=args.overwrite, border_threshold=args.border_threshold,
            soft=args.soft, scheduler=args.scheduler, window=args.window,
        )
    print(out)
    if export_out is not None:
        with output_lock(export_out):
            print(export(out, args.images, export_out, fmt=args.format, overwrite=args.overwrite))
    return 0
