"""A null-modem cable between two pseudo-terminals, relayed on the event loop.

Why not socat: it is one more package to install; this is the same thing (`socat
pty,raw,echo=0 pty,raw,echo=0`) in a few lines.  Each end is a real tty device that
pyserial opens by path, so the daemons exercise their real serial transport.  A pty
does not throttle to the baud rate (docs/ARCHITECTURE.md §7): this cable is as fast as the host,
unless `line_baud` models a line (each burst read is handed on when its last bit would
have arrived at 10 bits a byte).  `bit_error_rate` makes it a noisy line: every data bit
relayed is flipped with that probability, from a seeded generator per direction, so a
benchmark or test run is repeatable (the tap sees the bytes as delivered, flips included).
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
        line_baud: model this line rate (None: as fast as the host).
        bit_error_rate: probability that a relayed data bit arrives flipped.
        seed: of the bit-error generators ("a>b" uses seed, "b>a" seed + 1).

    Attributes:
        bytes_relayed: bytes handed to the far end, both ways.
        bits_flipped: bit errors injected, both ways.
    """

    def __init__(
        self,
        name: str = "cable",
        tap: Callable[[str, bytes], None] | None = None,
        *,
        line_baud: int | None = None,
        bit_error_rate: float = 0.0,
        seed: int = 0,
    ) -> None:
        if line_baud is not None and line_baud <= 0:
            raise ValueError(f"line_baud must be > 0, got {line_baud}")
        if not 0.0 <= bit_error_rate < 1.0:
            raise ValueError(f"bit_error_rate must be in [0, 1), got {bit_error_rate}")
        self.name = name
        self.tap = tap
        self.line_baud = line_baud
        self.bit_error_rate = bit_error_rate
        self._rngs = {"a>b": np.random.default_rng(seed), "b>a": np.random.default_rng(seed + 1)}
        self._line_free_s = {"a>b": 0.0, "b>a": 0.0}
        self._fds: list[int] = []
        self.a_path = ""
        self.b_path = ""
        self.bytes_relayed = 0
        self.bits_flipped = 0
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
        if self.bit_error_rate > 0:
            data = self._flip_bits(data, way)
        if self.line_baud is None:
            self._deliver(dst, data, way)
            return
        assert self._loop is not None
        now = self._loop.time()
        arrives_s = max(now, self._line_free_s[way]) + len(data) * 10 / self.line_baud
        self._line_free_s[way] = arrives_s  # strictly later each time: the timers keep order
        self._loop.call_at(arrives_s, self._deliver, dst, data, way)

    def _flip_bits(self, data: bytes, way: str) -> bytes:
        rng = self._rngs[way]
        n_bits = len(data) * 8
        flips = int(rng.binomial(n_bits, self.bit_error_rate))
        if flips == 0:
            return data
        at = rng.integers(0, n_bits, flips)
        damaged = np.frombuffer(data, dtype=np.uint8).copy()
        np.bitwise_xor.at(damaged, at // 8, (1 << (at % 8)).astype(np.uint8))
        self.bits_flipped += flips
        return damaged.tobytes()

    def _deliver(self, dst: int, data: bytes, way: str) -> None:
        if not self._fds:  # the cable was unplugged while bytes were on the line
            return
        try:
            written = os.write(dst, data)
        except (BlockingIOError, OSError):
            written = 0  # the far side is not reading: a real line loses bytes too
        self.bytes_relayed += written
        if self.tap is not None and written:
            self.tap(way, data[:written])
        if written < len(data):
            log.debug("%s: dropped %d bytes", self.name, len(data) - written)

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
