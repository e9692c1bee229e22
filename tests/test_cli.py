"""A subprocess ``--help`` smoke test for every command (as pycolmap does for its examples)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from colmask.cli import build_parser


def _commands():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = [[name] for name in sub.choices]
    if "eval" in sub.choices:
        eval_sub = next(a for a in sub.choices["eval"]._actions if a.dest == "eval_kind")
        names += [["eval", kind] for kind in eval_sub.choices]
    return names


def test_the_foundation_commands_exist():
    commands = {tuple(c) for c in _commands()}
    assert {("masks",), ("plugins",), ("eval",)} <= commands


@pytest.mark.parametrize("command", _commands(), ids=" ".join)
def test_help(command):
    result = subprocess.run(
        [sys.executable, "-m", "colmask", *command, "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert f"usage: colmask {' '.join(command)}" in result.stdout
    # an option whose default is the preset's says so in words, not "(default: None)"
    assert "default: None" not in " ".join(result.stdout.split())


def test_top_level_help_and_version():
    out = subprocess.run(
        [sys.executable, "-m", "colmask", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "masks" in out and "plugins" in out
    version = subprocess.run(
        [sys.executable, "-m", "colmask", "--version"], capture_output=True, text=True, check=True
    ).stdout
    assert version.startswith("colmask ")


def test_no_command_is_a_usage_error():
    result = subprocess.run([sys.executable, "-m", "colmask"], capture_output=True, text=True)
    assert result.returncode == 2 and "usage:" in result.stderr
