"""``colmask synth -o DIR [--preset NAME] [--frames N] [--size WxH] [--seed S]``."""

from __future__ import annotations

import argparse

from colmask.cli.common import add_output
from colmask.errors import ColmaskError


def parse_size(text: str) -> tuple[int, int]:
    """``"640x360"`` -> (640, 360)."""
    width, sep, height = text.lower().partition("x")
    try:
        if not sep:
            raise ValueError
        return int(width), int(height)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size takes WIDTHxHEIGHT, got {text!r}") from None


def add_parser(subparsers) -> None:
    from colmask.synth.presets import PRESETS

    parser = subparsers.add_parser(
        "synth", help="render a synthetic tower-crane sequence with ground truth",
        description="Render a construction site seen from a tower-crane trolley camera, with "
        "hook, cables and load hanging below it, plus ground truth: occluder masks "
        "(gt/masks, COLMAP naming, 0 = invalid), border mask, true COLMAP model "
        "(gt/sparse), scene depth (gt/depth), scene and occluder point clouds, meta.json.",
    )
    add_output(parser, help="output folder (gets images/ and gt/)")
    parser.add_argument(
        "--preset", choices=list(PRESETS), default="crane-small",
        help="scene, camera and occluder settings (default: crane-small, 24 frames at "
        "320x180 for tests; crane-easy 60 at 640x360; crane-hard: weak temporal boundaries; "
        "crane-traffic: crane-easy with vehicles and walkers moving on the ground; "
        "crane-paper: 308 at 1882x1056 like the paper's Scene B)",
    )
    parser.add_argument("--frames", type=int, help="number of frames (default: the preset's)")
    parser.add_argument("--size", type=parse_size, metavar="WxH",
                        help="image size in px, e.g. 640x360 (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed; the same seed gives byte-identical output (default 0)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.synth import generate

    if args.seed < 0:
        raise ColmaskError(f"--seed must be >= 0, got {args.seed}")
    out = generate(args.out, preset=args.preset, seed=args.seed, frames=args.frames,
                   size=args.size, overwrite=args.overwrite)
    print(out)
    return 0
