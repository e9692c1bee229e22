"""``colmask apply-masks DATABASE --masks MASKS -o NEW_DATABASE``: mask an existing database."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_output


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "apply-masks", help="masked copy of an existing COLMAP database, re-verified",
        description="Copy a COLMAP database (3.8 or later), delete the keypoints that fall in "
        "masked pixels (0 in MASKS/<image name>.png) with their descriptors and matches, "
        "renumber the remaining matches and re-run geometric verification on the copy. "
        "The original database is never modified. Use it when features were extracted "
        "before the masks existed: COLMAP does not re-extract images already in a "
        "database, so new masks would be silently ignored. Writes NEW_DATABASE and "
        "NEW_DATABASE.report.json.",
    )
    parser.add_argument("database", type=Path, help="existing COLMAP database (read only)")
    parser.add_argument("--masks", type=Path, required=True,
                        help="mask folder, COLMAP naming and polarity (0 = invalid)")
    add_output(parser, help="new database file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from colmask.sparse.database import apply_masks

    out = apply_masks(args.database, args.masks, args.out, overwrite=args.overwrite)
    report = json.loads(out.with_name(out.name + ".report.json").read_text())
    print(f"keypoints {report['keypoints_before']} -> {report['keypoints_after']}, "
          f"matches {report['matches_before']} -> {report['matches_after']}, "
          f"{report['verified_pairs']} verified pairs; wrote {out}")
    return 0
