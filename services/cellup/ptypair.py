"""A null-modem cable between two pseudo-terminals, relayed on the event loop.

Why not socat: it is one more package to install; this is the same thing (`socat
pty,raw,echo=0 pty,raw,echo=0`) in a few lines.  Each end is a real tty device that
pyserial opens by path, so the daemons exercise their real serial transport.  A pty
does not throttle to the baud rate (DESIGN.md §7): this cable is as fast as the host.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import pty
import tty
from collections.abc import Callable
from types import TracebackType

import numpy as np

log = logging.getLogger(__name__)

_CHUNK_BYTES = 4096


class PtyPair:
    """Two tty devices `a_path` and `b_path`; bytes written to one are read from the other.

    Use as `async with PtyPair(name) as cable:`; the relay runs on the running loop.

    Args:
        name: for the log.
        tap: a line monitor: gets ("a>b" or "b>a", bytes) for everything relayed.
        seed: of the bit errors (below).

    Attributes:
        bit_error_rate: the probability that each relayed bit is flipped, both ways (a noisy
            line; `workcell soak`'s serial-noise fault sets it for a while).  The tap sees
            the bytes as corrupted, i.e. what went down the line.
        bits_flipped: how many bits the noise has flipped so far.
    """

    def __init__(
        self, name: str = "cable", tap: Callable[[str, bytes], None] | None = None, seed: int = 0
    ) -> None:
        self.name = name
        self.tap = tap
        self.bit_error_rate = 0.0
        self.bits_flipped = 0
        self._noise = np.random.default_rng(seed)
        self._fds: list[int] = []
        self.a_path = ""
        self.b_path = ""
        self.bytes_relayed = 0
        self._loop: asyncio.AbstractEventLoop | None = None

    async def __aenter__(self) -> PtyPair:
        self._loop = asyncio.get_running_loop()
        master_a, slave_a = pty.openpty()
        master_b, slave_b = pty.openpty()
        self._fds = [master_a, slave_a, master_b, slave_b]
        for fd in (slave_a, slave_b):
            tty.setraw(fd)  # no echo, no line discipline: a clean 8-bit line
        for fd in (master_a, master_b):
            os.set_blocking(fd, False)
        self.a_path, self.b_path = os.ttyname(slave_a), os.ttyname(slave_b)
        # The slave ends stay open here so a daemon can close and reopen its end.
        self._loop.add_reader(master_a, self._relay, master_a, master_b, "a>b")
        self._loop.add_reader(master_b, self._relay, master_b, master_a, "b>a")
        log.info("%s: %s <-> %s", self.name, self.a_path, self.b_path)
        return self

    def url(self, end: str, baud: int = 115_200) -> str:
        """The `serial://` URL of end "a" or "b"."""
        path = self.a_path if end == "a" else self.b_path
        return f"serial://{path}?baud={baud}"

    def _relay(self, src: int, dst: int, way: str) -> None:
        try:
            data = os.read(src, _CHUNK_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: nobody has the other side open right now
            return
        if self.bit_error_rate > 0.0:
            data = self._corrupt(data)
        try:
            written = os.write(dst, data)
        except (BlockingIOError, OSError):
            written = 0  # the far side is not reading: a real line loses bytes too
        self.bytes_relayed += written
        if self.tap is not None and written:
            self.tap(way, data[:written])
        if written < len(data):
            log.debug("%s: dropped %d bytes", self.name, len(data) - written)

    def _corrupt(self, data: bytes) -> bytes:
        """`data` with each bit flipped with probability `bit_error_rate`."""
        flips = int(self._noise.binomial(len(data) * 8, self.bit_error_rate))
        if not flips:
            return data
        noisy = np.frombuffer(data, np.uint8).copy()
        bits = self._noise.integers(0, len(data) * 8, flips)
        np.bitwise_xor.at(noisy, bits // 8, (1 << (bits % 8)).astype(np.uint8))
        self.bits_flipped += flips
        return noisy.tobytes()

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._loop is not None
        for fd in self._fds[0::2]:
            self._loop.remove_reader(fd)
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds = []
