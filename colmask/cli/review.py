"""``colmask review MASKS --images IMAGES -o review.html``: a page to check every mask."""

from __future__ import annotations

from pathlib import Path

from colmask.cli.common import add_output


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "review",
        help="one self-contained HTML gallery of the masks, worst first, to check before MVS",
        description="Every image with its occluders tinted, its occluder share and the "
        "segmenter's verdicts (prompts.json, masks_report.json), abstained and warned images "
        "first; keys: left/right or j/k, Enter to zoom. Needs no server: open the file.",
    )
    parser.add_argument("masks", type=Path, help="colmask mask folder (0 = invalid)")
    parser.add_argument(
        "--images", type=Path, required=True, help="the image folder the masks belong to"
    )
    add_output(parser, help="the HTML file to write")
    parser.add_argument(
        "--max-side", type=int, metavar="PX",
        help="longest side of each embedded frame in px (480)",
    )
    parser.set_defaults(func=run)


def run(args) -> int:
    from colmask.errors import ColmaskError
    from colmask.files import output_lock
    from colmask.reports.review import ReviewOptions, write

    options = ReviewOptions()
    if args.max_side is not None:
        if args.max_side < 16:
            raise ColmaskError(f"--max-side must be at least 16 px, got {args.max_side}")
        options = ReviewOptions(max_side=args.max_side)
    with output_lock(args.out):
        out = write(args.masks, args.images, args.out, options=options, overwrite=args.overwrite)
    print(out)
    return 0
