"""Shared by every plugin's tests: third-party plugins stay out, and the network is blocked.

``no_network`` is autouse: any DNS lookup or socket connect raises, so a test
passes only if the code under it never reaches for a hub or a download.
"""

from __future__ import annotations

import os
import socket
import sys

import pytest

os.environ.setdefault("COLMASK_PROGRESS", "0")
sys._called_from_test = True  # colmask.plugins skips entry points unless COLMASK_LOAD_PLUGINS
# HF_HUB_OFFLINE / YOLO_OFFLINE are deliberately not set here: the plugins must set them


class NetworkBlocked(OSError):
    """A test tried to reach the network."""


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise NetworkBlocked(f"network access attempted in a test: {args[:2]}")

    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)


@pytest.fixture
def fresh_registry():
    """The colmask plugin registry rebuilt before and after the test."""
    from colmask import plugins

    plugins.reset()
    yield plugins
    plugins.reset()
