"""Fixtures for the integration tests (``tests/conftest.py`` does not reach this folder)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("COLMASK_PROGRESS", "0")
sys._called_from_test = True  # third-party plugins stay out of tests (colmask.plugins)


@pytest.fixture(scope="session")
def crane_small(tmp_path_factory) -> Path:
    """A ``crane-small`` sequence folder (``images/``, ``gt/``), built once per session."""
    from colmask.synth import generate

    return generate(tmp_path_factory.mktemp("synth") / "crane-small", preset="crane-small", seed=0)
