"""Shared fixtures.  Sub-folders mirror the packages: tests/protocol, tests/cell, ..."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from cell.cspace import warm_up


@pytest.fixture(scope="session", autouse=True)
def compiled_kernel() -> None:
    """Compile (first run on a machine) or load the C-space kernel once, in this process,
    before any test starts a daemon: the subprocesses then load it from numba's cache
    instead of each compiling it against its own start-up timeout."""
    warm_up()


@pytest.fixture(autouse=True)
def private_state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Each test (and every process it starts) keeps its cell credentials in its own
    `$XDG_STATE_HOME`: none of the user's, and none left over from another test's router
    (a session with credentials cannot join a router without access control)."""
    state = tmp_path / "state"
    monkeypatch.setenv("XDG_STATE_HOME", str(state))
    return state


def free_tcp_port() -> int:
    """A loopback TCP port that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def tcp_port() -> int:
    """A free loopback port for a test's router."""
    return free_tcp_port()
