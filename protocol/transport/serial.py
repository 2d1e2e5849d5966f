"""The serial transport: protocol messages over an RS-232 line (or a pty), as in the 1990 cell.

Frames are COBS-stuffed, CRC-16-checked and delimited by zero bytes
(`protocol.transport.framing`), so the receiver resynchronises after noise; a bad
frame is counted in `stats` and dropped, never delivered.  pyserial calls are
blocking, so reads and writes run on this transport's own two threads
(`run_in_executor`), never on the loop; one reader task dispatches frames to
the subscriptions.

A serial line has no router, so liveliness is done with heartbeats: a held token
sends a LIVELINESS frame every `heartbeat_s` and a "gone" frame when released;
the far end reports a token lost after `3 × heartbeat_s` without one.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager, suppress

import serial

from protocol.codec import MAX_PAYLOAD_BYTES
from protocol.errors import DecodeError, LinkClosed, LinkTimeout, TransportError
from protocol.transport.base import KeyFilter, Sample, Transport, TransportStats
from protocol.transport.channel import Channel
from protocol.transport.framing import (
    FrameDecoder,
    LivelinessFrame,
    MessageFrame,
    frame,
    liveliness_content,
    message_content,
    parse_content,
)
from protocol.transport.keyexpr import matches

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115_200
DEFAULT_HEARTBEAT_S = 0.5
MISSED_HEARTBEATS = 3
READ_TIMEOUT_S = 0.05
"""pyserial read timeout: bounds how long `close()` waits for the reader thread."""
MAX_FRAME_BYTES = MAX_PAYLOAD_BYTES + MAX_PAYLOAD_BYTES // 254 + 80


class SerialTransport(Transport):
    """One serial port.

    Args:
        port: device path, e.g. /dev/ttyUSB0 or a pty's /dev/pts/N.
        baud: line rate (a pty ignores it).
        heartbeat_s: liveliness heartbeat period.
        chunk_bytes: default transfer chunk size (small: a chunk is one frame on the line).
        write_timeout_s: a write that cannot complete in this time raises LinkTimeout.
    """

    def __init__(
        self,
        port: str,
        baud: int = DEFAULT_BAUD,
        *,
        heartbeat_s: float = DEFAULT_HEARTBEAT_S,
        chunk_bytes: int = 1024,
        write_timeout_s: float = 5.0,
    ) -> None:
        if baud <= 0 or heartbeat_s <= 0 or chunk_bytes < 1:
            raise ValueError("baud, heartbeat_s and chunk_bytes must be positive")
        self.port = port
        self.baud = baud
        self.heartbeat_s = heartbeat_s
        self.chunk_bytes = chunk_bytes
        self.write_timeout_s = write_timeout_s
        self.url = f"serial://{port}?baud={baud}"
        self.stats = TransportStats()
        self.decoder = FrameDecoder(MAX_FRAME_BYTES, self.stats)
        self._serial: serial.Serial | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._reader: asyncio.Task[None] | None = None
        self._write_lock = asyncio.Lock()
        self._subscribers: list[tuple[str, KeyFilter | None, Channel[Sample]]] = []
        self._watchers: list[tuple[str, Channel[tuple[str, bool]]]] = []
        self._alive: dict[str, float] = {}  # token key → loop time of its last heartbeat

    async def open(self) -> None:
        """Open the port (off the loop) and start the reader task."""
        if self._serial is not None:
            return
        loop = asyncio.get_running_loop()
        executor = ThreadPoolExecutor(
            max_workers=2, thread_name_prefix=f"serial{self.port.replace('/', '-')}"
        )
        try:
            self._serial = await loop.run_in_executor(
                executor,
                lambda: serial.Serial(
                    self.port, self.baud, timeout=READ_TIMEOUT_S, write_timeout=self.write_timeout_s
                ),
            )
        except (serial.SerialException, OSError, ValueError) as err:
            executor.shutdown(wait=False)
            raise TransportError(f"{self.url}: cannot open: {err}") from err
        self._executor = executor
        self._reader = asyncio.create_task(self._read_loop(), name=f"serial.read[{self.port}]")
        log.info("serial %s open at %d baud", self.port, self.baud)

    async def close(self) -> None:
        """Stop the reader, close the port (off the loop); idempotent."""
        port, self._serial = self._serial, None
        if port is None:
            return
        if self._reader is not None:
            self._reader.cancel()
            await asyncio.gather(self._reader, return_exceptions=True)
        executor, self._executor = self._executor, None
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(executor, port.close)
        if executor is not None:
            await asyncio.to_thread(executor.shutdown)
        self._end_all()
        log.info("serial %s closed", self.port)

    def _end_all(self) -> None:
        for _, _, samples in self._subscribers:
            samples.close()
        for _, changes in self._watchers:
            changes.close()

    def _port(self) -> serial.Serial:
        if self._serial is None:
            raise LinkClosed(self.url)
        return self._serial

    async def _write(self, data: bytes) -> None:
        port = self._port()
        loop = asyncio.get_running_loop()
        async with self._write_lock:
            try:
                await loop.run_in_executor(self._executor, port.write, data)
            except serial.SerialTimeoutException as err:
                raise LinkTimeout(f"write to {self.port}", self.write_timeout_s) from err
            except (serial.SerialException, OSError) as err:
                raise LinkClosed(self.url) from err

    async def publish(self, key: str, payload: bytes) -> None:
        """Send one MESSAGE frame.  ValueError for a key that is not a workcell message key."""
        await self._write(frame(message_content(key, payload)))
        self.stats.sent += 1

    async def _read_loop(self) -> None:
        port = self._port()
        loop = asyncio.get_running_loop()
        while True:
            try:
                data = await loop.run_in_executor(
                    self._executor, lambda: port.read(max(1, port.in_waiting))
                )
            except (serial.SerialException, OSError) as err:
                log.error("serial %s lost: %s", self.port, err)
                self._end_all()
                return
            if data:
                for content in self.decoder.feed(data):
                    self._dispatch(content)
            self._expire(loop.time())

    def _dispatch(self, content: bytes) -> None:
        try:
            parsed = parse_content(content)
        except DecodeError as err:
            self.stats.reject("layout")
            log.warning("serial %s: bad frame: %s", self.port, err)
            return
        if isinstance(parsed, MessageFrame):
            keyexpr = str(parsed.key)
            sample = Sample(keyexpr, parsed.payload)
            for pattern, accept, channel in self._subscribers:
                if matches(pattern, keyexpr) and (accept is None or accept(keyexpr)):
                    channel.offer(sample)
        elif isinstance(parsed, LivelinessFrame):
            self._heard(parsed)

    def _heard(self, beat: LivelinessFrame) -> None:
        was_alive = beat.key in self._alive
        if beat.alive:
            self._alive[beat.key] = asyncio.get_running_loop().time()
        else:
            self._alive.pop(beat.key, None)
        if was_alive != beat.alive:
            self._notify(beat.key, beat.alive)

    def _expire(self, now: float) -> None:
        limit = now - MISSED_HEARTBEATS * self.heartbeat_s
        for k in [k for k, seen in self._alive.items() if seen < limit]:
            del self._alive[k]
            log.warning("serial %s: %s missed %d heartbeats", self.port, k, MISSED_HEARTBEATS)
            self._notify(k, False)

    def _notify(self, keyexpr: str, is_alive: bool) -> None:
        for pattern, channel in self._watchers:
            if matches(pattern, keyexpr):
                channel.offer((keyexpr, is_alive))

    @asynccontextmanager
    async def subscribe(
        self,
        keyexpr: str,
        *,
        maxsize: int = 1024,
        latest_only: bool = False,
        accept: KeyFilter | None = None,
    ) -> AsyncIterator[AsyncIterator[Sample]]:
        """Receive MESSAGE frames whose key matches `keyexpr` until the context exits."""
        self._port()
        channel: Channel[Sample] = Channel(
            maxsize, latest_only, self.stats, f"{self.url} {keyexpr}"
        )
        entry = (keyexpr, accept, channel)
        self._subscribers.append(entry)
        try:
            yield channel
        finally:
            self._subscribers.remove(entry)
            channel.close()

    @asynccontextmanager
    async def liveliness_token(self, keyexpr: str) -> AsyncIterator[None]:
        """Send heartbeats for `keyexpr` until the context exits, then a goodbye."""
        beat = frame(liveliness_content(keyexpr, True))

        async def heartbeat() -> None:
            while True:
                with suppress(
                    TransportError
                ):  # a stalled line: keep trying, the far end times us out
                    await self._write(beat)
                await asyncio.sleep(self.heartbeat_s)

        task = asyncio.create_task(heartbeat(), name=f"serial.heartbeat[{keyexpr}]")
        try:
            yield
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            if self._serial is not None:
                with suppress(TransportError):
                    await self._write(frame(liveliness_content(keyexpr, False)))

    @asynccontextmanager
    async def watch_liveliness(
        self, keyexpr: str
    ) -> AsyncIterator[AsyncIterator[tuple[str, bool]]]:
        """(key, alive) for heartbeating tokens matching `keyexpr`: those alive now first."""
        self._port()
        channel: Channel[tuple[str, bool]] = Channel(
            256, False, self.stats, f"{self.url} alive {keyexpr}"
        )
        for k in self._alive:
            if matches(keyexpr, k):
                channel.offer((k, True))
        entry = (keyexpr, channel)
        self._watchers.append(entry)
        try:
            yield channel
        finally:
            self._watchers.remove(entry)
            channel.close()
