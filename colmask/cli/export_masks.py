"""``colmask export-masks MASKS --images IMAGES -o OUT --format F``: masks for other tools."""

from __future__ import annotations

from pathlib import Path

from colmask.cli.common import add_output


def add_parser(subparsers) -> None:
    from colmask.io.exports import FORMATS

    formats = "; ".join(f"{f.name}: {f.help}" for f in FORMATS.values())
    parser = subparsers.add_parser(
        "export-masks",
        help="write colmask masks in the naming and polarity of another tool",
        description="Convert a colmask mask folder for ODM, nerfstudio, instant-ngp, 3DGS, "
        "Metashape, RealityCapture, Meshroom, COLMAP or OpenMVS (docs/formats.md).",
    )
    parser.add_argument("masks", type=Path, help="colmask mask folder (0 = invalid)")
    parser.add_argument(
        "--images", type=Path, required=True, help="the image folder the masks belong to"
    )
    add_output(
        parser,
        help="output folder (for nerfstudio: the data folder that holds transforms.json)",
    )
    add_format(parser, required=True)
    parser.epilog = f"formats: {formats}"
    parser.set_defaults(func=run)


def add_format(parser, *, required: bool, default: str | None = None) -> None:
    """``--format``, checked by :func:`colmask.io.exports.get_format` (which names the known
    ones) rather than by argparse, so a typo gets colmask's one-line error."""
    from colmask.io.exports import FORMATS

    parser.add_argument(
        "--format", required=required, default=default, metavar="F",
        help=f"one of {', '.join(FORMATS)}"
        + (f" (default: {default})" if default else ""),
    )


def run(args) -> int:
    from colmask.files import output_lock
    from colmask.io.exports import export

    with output_lock(args.out):
        out = export(args.masks, args.images, args.out, fmt=args.format, overwrite=args.overwrite)
    print(out)
    return 0
