"""``colmask plugins``: every registered component with its plugin, version and kind."""

from __future__ import annotations

import argparse
import json


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "plugins", help="list installed plugins and what they register",
        description="List every registered segmenter, matcher, MVS backend and depth filter.",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.plugins import registry

    rows = [
        {"name": r.name, "kind": r.kind, "plugin": r.plugin, "version": r.version,
         "description": r.cls.description}
        for kind in registry().values() for r in kind.values()
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    header = ["kind", "name", "plugin", "version", "description"]
    widths = {h: max([len(h)] + [len(str(row[h])) for row in rows]) for h in header}
    print("  ".join(h.ljust(widths[h]) for h in header).rstrip())
    for row in rows:
        print("  ".join(str(row[h]).ljust(widths[h]) for h in header).rstrip())
    return 0
