"""Shared fixtures.  Sub-folders mirror the packages: tests/protocol, tests/cell, ..."""

from __future__ import annotations

import socket

import pytest


def free_tcp_port() -> int:
    """A loopback TCP port that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def tcp_port() -> int:
    """A free loopback port for a test's router."""
    return free_tcp_port()
