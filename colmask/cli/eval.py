"""``colmask eval KIND ...``: one subcommand per evaluation (masks, sparse, dense).

Each lives in ``colmask/cli/eval_<kind>.py`` with ``add_parser(subparsers)``.
"""

from __future__ import annotations

import importlib

KINDS = ("masks", "sparse", "dense")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval", help="measure masks, sparse models or dense clouds against ground truth",
        description="Measure colmask's outputs against ground truth.",
    )
    kinds = parser.add_subparsers(dest="eval_kind", metavar="KIND", required=True)
    for kind in KINDS:
        try:
            module = importlib.import_module(f"colmask.cli.eval_{kind}")
        except ModuleNotFoundError as exc:
            if exc.name != f"colmask.cli.eval_{kind}":
                raise
            continue
        module.add_parser(kinds)
