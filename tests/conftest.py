"""Shared fixtures: small synthetic scenes built once per test session."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("COLMASK_PROGRESS", "0")
sys._called_from_test = True  # third-party plugins stay out of tests (colmask.plugins)

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def crane_small(tmp_path_factory) -> Path:
    """A ``crane-small`` sequence folder (``images/``, ``gt/``), built once per session."""
    from colmask.synth import generate

    return generate(tmp_path_factory.mktemp("synth") / "crane-small", preset="crane-small", seed=0)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (small real image sets); tests that need it skip without it."""
    if not SHARED_DATA.is_dir():
        pytest.skip("shared data folder not available")
    return SHARED_DATA


def pytest_collection_modifyitems(config, items):
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except ImportError:
        has_cuda = False
    if not has_cuda:
        skip = pytest.mark.skip(reason="needs a CUDA device")
        for item in items:
            if "gpu" in item.keywords:
                item.add_marker(skip)
