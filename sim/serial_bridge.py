"""Emulate the serial G64 bridge on a pseudo-terminal: the controller's serial hookup, exercised.

The real cell would reach its G64 rack through a bridge on an RS-232 line; here the
register map (normally the sim's `PlantRegisterMap`, or the daemon's `WorldRegisterMap`,
both with the drive watchdog of protocol/PROTOCOL.md §6.1 that a real bridge must have) is
served with
`protocol.g64.serve_register_map` over a `protocol` serial transport, and the
controller opens the other end of a virtual null-modem cable:

    controller ─ /dev/pts/B ══ pump ══ /dev/pts/A ─ SerialTransport ─ serve_register_map ─ regmap

A single pty pair is not enough because the serial transport (pyserial) opens its
port by path and a pty's master side has none, so the cable is two pty pairs whose
masters are joined by a byte pump on the event loop (non-blocking fds, `add_reader`),
the way ``socat pty,raw,echo=0 pty,raw,echo=0`` does.  A pty does not throttle, so
the pump can model the line rate (`line_baud`, 10 bits per byte) for realistic timing.

Use:

    async with SerialBridge(PlantRegisterMap(plant)) as bridge:
        print(bridge.device_path)          # the controller: --g64 serial://<path>
        ...                                # serving until the block exits

or, in a daemon's task group, ``tg.create_task(bridge.run(ready=print), name="sim.serial-g64")``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import pty
import tty
from collections.abc import Callable
from types import TracebackType
from typing import Self

from protocol.bus import Bus
from protocol.g64 import serve_register_map
from protocol.g64.registers import RegisterMap
from protocol.keys import DEFAULT_CELL
from protocol.transport.serial import DEFAULT_BAUD, SerialTransport

log = logging.getLogger(__name__)

PUMP_CHUNK_BYTES = 4096
WRITE_STALL_S = 0.5
"""A far end that has not drained the pty for this long loses the bytes (counted): an overrun."""


class _PtyPair:
    """One raw pty pair; the slave fd stays open so the master never sees EIO when a user closes."""

    def __init__(self) -> None:
        self.master_fd, self.slave_fd = pty.openpty()
        tty.setraw(self.slave_fd)
        os.set_blocking(self.master_fd, False)
        self.path = os.ttyname(self.slave_fd)

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


class SerialBridge:
    """Serves a register map over a virtual serial line; `device_path` is the controller's end.

    Args:
        regmap: the register map to serve (e.g. `sim.registers.PlantRegisterMap`).
        cell: the cell name in the message keys.
        party: who serves; the controller's `--g64 serial://PATH` expects "sim" unless
            its URL says `?server=PARTY`.
        line_baud: model this line rate in the pump (None: as fast as the pty goes).

    Attributes:
        dropped_bytes: bytes lost because the far end did not read them.
        pumped_bytes: bytes carried, both directions.
    """

    def __init__(
        self,
        regmap: RegisterMap,
        *,
        cell: str = DEFAULT_CELL,
        party: str = "sim",
        line_baud: int | None = None,
    ) -> None:
        if line_baud is not None and line_baud <= 0:
            raise ValueError(f"line_baud must be > 0, got {line_baud}")
        self.regmap = regmap
        self.cell = cell
        self.party = party
        self.line_baud = line_baud
        self.dropped_bytes = 0
        self.pumped_bytes = 0
        self.bus: Bus | None = None
        self._device_path: str | None = None
        self._task: asyncio.Task[None] | None = None

    @property
    def device_path(self) -> str:
        """The pty the controller opens (available once the bridge runs)."""
        if self._device_path is None:
            raise RuntimeError("the serial bridge is not running")
        return self._device_path

    async def run(self, ready: Callable[[str], object] | None = None) -> None:
        """Open the cable, call `ready(device_path)`, serve until cancelled, then close it all."""
        bridge_end, controller_end = _PtyPair(), _PtyPair()
        try:
            line = SerialTransport(bridge_end.path, self.line_baud or DEFAULT_BAUD)
            async with line, asyncio.TaskGroup() as tg:
                self.bus = Bus(line, cell=self.cell, party=self.party)
                tg.create_task(
                    self._pump(controller_end.master_fd, bridge_end.master_fd),
                    name="sim.serial-g64.pump-in",
                )
                tg.create_task(
                    self._pump(bridge_end.master_fd, controller_end.master_fd),
                    name="sim.serial-g64.pump-out",
                )
                tg.create_task(
                    serve_register_map(self.bus, self.regmap), name="sim.serial-g64.serve"
                )
                self._device_path = controller_end.path
                log.info("serial G64 bridge on %s (party %s)", controller_end.path, self.party)
                if ready is not None:
                    ready(controller_end.path)
        finally:
            self._device_path = None
            bridge_end.close()
            controller_end.close()

    async def _pump(self, src_fd: int, dst_fd: int) -> None:
        """Copy bytes from one pty master to the other, optionally at the modelled line rate."""
        loop = asyncio.get_running_loop()
        readable = asyncio.Event()
        loop.add_reader(src_fd, readable.set)
        try:
            while True:
                await readable.wait()
                readable.clear()
                try:
                    data = os.read(src_fd, PUMP_CHUNK_BYTES)
                except BlockingIOError:
                    continue
                except OSError as err:
                    if err.errno != errno.EIO:
                        raise
                    continue  # transient while a user reopens its end
                if self.line_baud is not None:
                    await asyncio.sleep(len(data) * 10 / self.line_baud)
                await self._write_all(dst_fd, data)
        finally:
            loop.remove_reader(src_fd)

    async def _write_all(self, fd: int, data: bytes) -> None:
        """Write without blocking the loop; bytes the far end leaves unread too long are dropped."""
        loop = asyncio.get_running_loop()
        view = memoryview(data)
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                n = 0
            self.pumped_bytes += n
            view = view[n:]
            if not view:
                return
            writable = asyncio.Event()
            loop.add_writer(fd, writable.set)
            try:
                async with asyncio.timeout(WRITE_STALL_S):
                    await writable.wait()
            except TimeoutError:
                self.dropped_bytes += len(view)
                log.warning("serial G64 bridge: far end not reading, %d bytes dropped", len(view))
                return
            finally:
                loop.remove_writer(fd)

    async def __aenter__(self) -> Self:
        """Start `run` in a task and wait until the device path exists."""
        started: asyncio.Future[str] = asyncio.get_running_loop().create_future()

        def ready(path: str) -> None:
            if not started.done():
                started.set_result(path)

        task = asyncio.create_task(self.run(ready), name="sim.serial-g64")
        self._task = task
        waiters: set[asyncio.Future[object]] = {task, started}  # type: ignore[arg-type]
        await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            task.result()  # raises why it failed to start
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
