"""Protocol fixtures: a null-modem cable between two real pseudo-terminals."""

from __future__ import annotations

import os
import pty
import select
import threading
import tty
from collections.abc import Iterator
from dataclasses import dataclass

import pytest


@dataclass
class PtyCable:
    """Two tty paths joined back to back by a relay thread; `inject_*` writes noise onto a side."""

    a_path: str
    b_path: str
    _master_a: int
    _master_b: int

    def inject_to_b(self, data: bytes) -> None:
        """Bytes that the device at `b_path` will read, as if from line noise."""
        os.write(self._master_b, data)


def _relay(master_a: int, master_b: int, stop: threading.Event) -> None:
    peer = {master_a: master_b, master_b: master_a}
    while not stop.is_set():
        ready, _, _ = select.select(list(peer), [], [], 0.05)
        for fd in ready:
            try:
                data = os.read(fd, 65536)
            except OSError:  # the slave side is not open (yet / any more)
                continue
            os.write(peer[fd], data)


@pytest.fixture
def pty_cable() -> Iterator[PtyCable]:
    """A serial cable on two pty pairs; each end is a real tty pyserial opens by path."""
    master_a, slave_a = pty.openpty()
    master_b, slave_b = pty.openpty()
    for fd in (slave_a, slave_b):
        tty.setraw(fd)  # no echo or newline translation before pyserial configures the port
    stop = threading.Event()
    thread = threading.Thread(
        target=_relay, args=(master_a, master_b, stop), name="pty-cable", daemon=True
    )
    thread.start()
    try:
        yield PtyCable(os.ttyname(slave_a), os.ttyname(slave_b), master_a, master_b)
    finally:
        stop.set()
        thread.join(timeout=2)
        for fd in (master_a, slave_a, master_b, slave_b):
            os.close(fd)
