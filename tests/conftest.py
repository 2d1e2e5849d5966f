"""Shared fixtures.  Sub-folders mirror the packages: tests/protocol, tests/cell, ..."""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterator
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
def restored_logging() -> Iterator[None]:
    """Put the root logger's handlers and level back after each test.

    An in-process CLI test runs a `main()` that configures root logging
    (`logging.basicConfig(force=True)`) onto the stderr of the moment: pytest's capture
    stream, closed after the test.  Left bound to it, every later log line of the run would
    print "--- Logging error ---" instead.
    """
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if handler not in handlers:
            root.removeHandler(handler)
            handler.close()
    for handler in handlers:
        root.addHandler(handler)  # those `force=True` removed; a no-op for the others
    root.setLevel(level)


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
