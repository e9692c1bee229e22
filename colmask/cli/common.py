"""Arguments that several commands share, spelled once."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from colmask.errors import ColmaskError


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds each option's default to its help, unless the help already says it or the
    default is None (the preset's value, or none, which the help says in words)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or "default" in text:
            return text
        return super()._get_help_string(action)


def add_commands(subparsers, modules: tuple[str, ...]) -> None:
    """Import each ``colmask.cli.<module>`` and let it add its subcommand."""
    for name in modules:
        importlib.import_module(f"colmask.cli.{name}").add_parser(subparsers)


def add_output(parser: argparse.ArgumentParser, *, help: str, required: bool = True) -> None:
    parser.add_argument("-o", "--out", type=Path, required=required, help=help)
    add_overwrite(parser)


def add_overwrite(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--overwrite", action="store_true", help="replace existing output instead of refusing"
    )


def add_preset(parser: argparse.ArgumentParser, presets, default: str = "paper") -> None:
    parser.add_argument(
        "--preset", choices=sorted(presets), default=default,
        help=f"named parameter set (default: {default}; 'paper' = the paper's Table A1)",
    )


def add_mask_margin(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mask-margin", type=float, metavar="PX",
        help="how far the dense stage grows each occluder of the masks, the frame border "
        "excepted: px at a 640 px longest side, scaled with the image (default 3: 3 px at "
        "640x360, 9 px at 1882x1056; 0 = the masks as they are, e.g. exact hand-made masks); "
        "give mvs and fuse the same value",
    )


def add_dynamic(parser: argparse.ArgumentParser, dest: str) -> None:
    """``--dynamic`` / ``--no-dynamic`` into ``dest`` (None when neither: the thresholds are
    chosen from the maps; docs/dense.md, "Which thresholds the default applies")."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--no-dynamic", dest=dest, action="store_false", default=None,
        help="fusion without APD-MVS's dynamic-consistency test (default: Table A1's "
        "thresholds where the maps show many agreeing views, as in a video sequence, "
        "relaxed ones where few agree, as in a photo set; docs/dense.md)",
    )
    group.add_argument(
        "--dynamic", dest=dest, action="store_true", default=None,
        help="fusion always with Table A1's dynamic-consistency thresholds (as the fusion "
        "preset paper)",
    )


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, help="also write the metrics to this JSON file")


def parse_options(pairs: list[str], flag: str = "--option") -> dict[str, object]:
    """``["k=v", ...]`` -> dict; values that look like numbers or booleans are converted
    (``colmask.plugins.create`` then converts each to the type its option declares)."""
    options: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ColmaskError(f"{flag} takes KEY=VALUE, got {pair!r}")
        options[key.replace("-", "_")] = _convert(value)
    return options


def _convert(value: str) -> object:
    lowered = value.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def add_options(parser: argparse.ArgumentParser, what: str, flag: str = "--option") -> None:
    """``--option KEY=VALUE`` (or ``flag``), repeatable: any option ``what`` declares."""
    parser.add_argument(
        flag, action="append", default=[], metavar="KEY=VALUE",
        help=f"any option of {what}, repeatable (`colmask plugins NAME` lists them)",
    )
