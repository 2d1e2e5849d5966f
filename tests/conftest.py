"""Shared fixtures.  Sub-folders mirror the packages: tests/protocol, tests/cell, ..."""

from __future__ import annotations

import socket

import pytest

from cell.cspace import warm_up


@pytest.fixture(scope="session", autouse=True)
def compiled_kernel() -> None:
    """Compile (first run on a machine) or load the C-space kernel once, in this process,
    before any test starts a daemon: the subprocesses then load it from numba's cache
    instead of each compiling it against its own start-up timeout."""
    warm_up()


def free_tcp_port() -> int:
    """A loopback TCP port that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def tcp_port() -> int:
    """A free loopback port for a test's router."""
    return free_tcp_port()
