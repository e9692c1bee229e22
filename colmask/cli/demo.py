"""``colmask demo [-o DIR]``: synthesise the built-in crane sequence and run everything on it."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_overwrite


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="synthesise a crane sequence and run the whole job on it (no downloads)",
        description="Synthesise the built-in crane-easy sequence into DIR/scene, run masks, "
        "SfM, MVS and fusion into DIR/work, evaluate against the ground truth and write "
        "DIR/work/report.md. Rerunning resumes.",
    )
    parser.add_argument("-o", "--out", type=Path, default=Path("colmask-demo"),
                        help="output folder (default: ./colmask-demo)")
    add_overwrite(parser)
    parser.add_argument("--preset", default="crane-easy", help="synthetic preset (crane-easy)")
    parser.add_argument("--mvs-preset", default="fast", help="PatchMatch preset (default: fast)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.pipeline.demo import demo

    print(demo(args.out, preset=args.preset, mvs_preset=args.mvs_preset,
               overwrite=args.overwrite))
    return 0
