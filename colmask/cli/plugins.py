"""``colmask plugins [NAME]``: every registered component with its plugin, version and kind;
with NAME, that component's options with their types, defaults and help."""

from __future__ import annotations

import argparse
import json

from colmask.errors import UnknownComponentError


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "plugins", help="list installed plugins and what they register",
        description="List every registered segmenter, matcher, MVS backend and depth filter; "
        "with NAME, the options that component takes (--option KEY=VALUE).",
    )
    parser.add_argument("name", nargs="?", help="a component: print its options")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run)


def _table(rows: list[dict], header: list[str]) -> None:
    widths = {h: max([len(h)] + [len(str(row[h])) for row in rows]) for h in header}
    print("  ".join(h.ljust(widths[h]) for h in header).rstrip())
    for row in rows:
        print("  ".join(str(row[h]).ljust(widths[h]) for h in header).rstrip())


def _describe(name: str, as_json: bool) -> int:
    from colmask.plugins import find, install_hint, options_of, registry

    found = find(name)
    if not found:
        every = sorted({n for kind in registry().values() for n in kind})
        raise UnknownComponentError(
            f"no component {name!r}; installed: {', '.join(every)}{install_hint(name)}")
    out = []
    for reg in found:
        options = [{"option": o.name, "type": o.type, "default": o.default,
                    "unit": o.unit, "help": o.help} for o in options_of(reg.cls)]
        out.append({"name": reg.name, "kind": reg.kind, "plugin": reg.plugin,
                    "version": reg.version, "description": reg.cls.description,
                    "options": options})
    if as_json:
        print(json.dumps(out, indent=2, default=str))
        return 0
    for i, entry in enumerate(out):
        if i:
            print()
        print(f"{entry['kind'].replace('_', ' ')} {entry['name']} ({entry['plugin']} "
              f"{entry['version']}): {entry['description']}")
        if not entry["options"]:
            print("  no options")
            continue
        rows = [{**o, "default": repr(o["default"]),
                 "help": o["help"] + (f" [{o['unit']}]" if o["unit"] else "")}
                for o in entry["options"]]
        _table(rows, ["option", "type", "default", "help"])
    return 0


def run(args: argparse.Namespace) -> int:
    from colmask.plugins import registry

    if args.name:
        return _describe(args.name, args.json)
    rows = [
        {"name": r.name, "kind": r.kind, "plugin": r.plugin, "version": r.version,
         "description": r.cls.description}
        for kind in registry().values() for r in kind.values()
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    _table(rows, ["kind", "name", "plugin", "version", "description"])
    return 0
