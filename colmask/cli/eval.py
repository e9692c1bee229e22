"""``colmask eval KIND ...``: one subcommand per evaluation (masks, sparse, dense).

Each lives in ``colmask/cli/eval_<kind>.py`` with ``add_parser(subparsers)``.
"""

from __future__ import annotations

from colmask.cli.common import add_commands

KINDS = ("masks", "sparse", "dense")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval", help="measure masks, sparse models or dense clouds against ground truth",
        description="Measure colmask's outputs against ground truth.",
    )
    kinds = parser.add_subparsers(dest="eval_kind", metavar="KIND", required=True)
    add_commands(kinds, tuple(f"eval_{kind}" for kind in KINDS))
