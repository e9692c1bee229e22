"""Test helpers: small scenes, and STAND-IN executables for binaries that cannot run here.

Each ``fake_*.py`` reads and writes the real binary's file formats (written from
the notes in ../shared/notes/, without importing colmask) but computes nothing
real; tests that use one say so.
"""

from __future__ import annotations

import stat
import sys
from pathlib import Path

FAKES = Path(__file__).resolve().parent


def stand_in(folder: Path, script: str, name: str) -> Path:
    """An executable ``folder/name`` that runs ``tests/fakes/<script>`` with this Python."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{FAKES / script}" "$0" "$@"\n')
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return path
