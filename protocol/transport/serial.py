"""The serial transport: protocol messages over an RS-232 line (or a pty), as in the 1990 cell.

Frames are COBS-stuffed, CRC-16-checked and delimited by zero bytes
(`protocol.transport.framing`), so the receiver resynchronises after noise; a bad
frame is counted in `stats` and dropped, never delivered.  pyserial calls are
blocking, so reads and writes run on this transport's own two threads
(`run_in_executor`), never on the loop; one reader task dispatches frames, one writer
task decides what goes on the line next.

What goes on the line, in this order of priority (PROTOCOL.md §5.4):

1. link frames: G64 cycles in their compact frames, liveliness heartbeats, then SYNC,
   SYNC-ACK, ACK.  A G64 request that cannot start on the line within `g64_deadline_s` of
   its `publish` is dropped, never sent late (a stale DAC write is dangerous; the
   controller counts a missed cycle), so it reaches the far end at most the deadline plus
   its own line time (4.6 ms at 115,200 baud) after it was asked for, before the
   controller's reply timeout (`DEFAULT_G64_DEADLINE_S`); a reply is only ever
   late, and the client ignores a late one.  These are written at once, ahead of anything
   not yet written.
2. the reliable *control* channel: every message not named below (STOP, TASK, VIA-POINT …).
3. telemetry (STATE, MOTOR-CURRENTS): sent once, unacknowledged; a newer one of the same
   key replaces one not yet sent.
4. the reliable *bulk* channel: transfers (SOF, chunks, EOF) and camera frames.

Classes 2-4 are paced to the line rate (`baud`, 10 bits a byte): the writer hands the port
a frame only when the previous one has nearly left the line, so a G64 cycle never waits
behind more than one frame (a bulk piece is ≤ 75 bytes: 6.5 ms at 115,200 baud).  The
reliable channels are selective-repeat ARQ (`protocol.transport.arq`): pieces of ≤ 64 bytes,
sequence numbers, ACKs with a bitmap, duplicates suppressed, in order within a channel
(control may overtake bulk; a transfer's messages keep their order).

Both ends may restart.  Each end picks a random epoch when it opens and sends SYNC(epoch)
every `SYNC_INTERVAL_S` until the far end answers SYNC-ACK(epoch); only then does it send
or accept DATA.  An end that sees a SYNC with an epoch it has not seen before knows the far
end is new: it restarts both numberings from 0 (re-sending whole every message not fully
acknowledged) and answers.  The line keeps order, so everything after the SYNC-ACK is
numbered afresh.  `arq=False` sends every message as a plain MESSAGE frame, unacknowledged,
G64 cycles too (the wire before the link layer, for a device that speaks only MESSAGE and
LIVELINESS frames); priorities, pacing and the G64 deadline stay.

A serial line has no router, so liveliness is done with heartbeats: a held token
sends a LIVELINESS frame every `heartbeat_s` and a "gone" frame when released;
the far end reports a token lost after `3 × heartbeat_s` without one.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import secrets
from collections import deque
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass, field

import serial

from protocol.codec import MAX_PAYLOAD_BYTES
from protocol.codes import Code
from protocol.errors import DecodeError, LinkClosed, LinkTimeout, TransportError
from protocol.keys import parse
from protocol.transport.arq import (
    DEFAULT_PIECE_BYTES,
    DEFAULT_RETRANSMIT_S,
    ArqReceiver,
    ArqSender,
    LinkStats,
)
from protocol.transport.base import (
    LivelinessWatch,
    LocalRoutes,
    Sample,
    Subscription,
    Transport,
)
from protocol.transport.framing import (
    MESSAGE_TYPES,
    AckFrame,
    DataFrame,
    Frame,
    FrameDecoder,
    LivelinessFrame,
    MessageFrame,
    SyncFrame,
    ack_content,
    data_content,
    frame,
    g64_content,
    liveliness_content,
    message_content,
    parse_content,
    sync_content,
)

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115_200
DEFAULT_HEARTBEAT_S = 0.5
MISSED_HEARTBEATS = 3
READ_TIMEOUT_S = 0.05
"""pyserial read timeout: bounds how long `close()` waits for the reader thread."""
MAX_FRAME_BYTES = MAX_PAYLOAD_BYTES + MAX_PAYLOAD_BYTES // 254 + 80
BITS_PER_BYTE = 10
"""8N1: a start bit, 8 data bits, a stop bit."""
DEFAULT_G64_DEADLINE_S = 0.04
"""Under the controller's reply timeout (`g64_timeout_s`, 50 ms) by the request's and reply's
line time: a request still unsent when the controller may already have given up on its cycle
(and computed the next) never reaches the drive; one that can still be answered in time is
not thrown away because a loaded host was a few milliseconds late."""
SYNC_INTERVAL_S = 0.2
PACING_LEAD_S = 0.002
"""Hand the port the next paced frame this long before the line is free (no idle gap)."""
MAX_PENDING_BYTES = 256 * 1024
"""Per reliable channel; a `publish` beyond it waits (up to `write_timeout_s`) for ACKs."""
MAX_URGENT_FRAMES = 64
IDLE_WAKE_S = 1.0
CLOSE_FLUSH_S = 1.0
"""`close` waits this long at most for reliable messages still unacknowledged (`workcell
send` publishes one message and closes: it must still get there)."""

CONTROL, BULK = 0, 1
"""The reliable channels (the DATA/ACK frames' channel byte)."""
G64_CODES = frozenset({Code.G64_REQUEST, Code.G64_REPLY})
TELEMETRY_CODES = frozenset({Code.STATE, Code.MOTOR_CURRENTS})
BULK_CODES = frozenset(
    {Code.START_OF_FILE, Code.BLOCKED, Code.TRAJECTORY, Code.END_OF_FILE, Code.FRAME}
)


@dataclass(slots=True)
class _Urgent:
    wire: bytes
    deadline_s: float = math.inf
    written: asyncio.Future[None] | None = None


@dataclass(slots=True)
class _Link:
    """The ARQ state of one open port: reset whenever the port is (re)opened."""

    stats: LinkStats
    senders: tuple[ArqSender, ArqSender]
    receivers: tuple[ArqReceiver, ArqReceiver]
    epoch: int = field(default_factory=lambda: secrets.randbits(32))
    synced: bool = False
    peer_epoch: int | None = None
    sync_ack_due: int | None = None
    next_sync_s: float = -math.inf
    acks_due: set[int] = field(default_factory=set)

    def reset_numbering(self) -> None:
        for sender in self.senders:
            sender.reset()
        for receiver in self.receivers:
            receiver.reset()
        self.acks_due.clear()


class SerialTransport(Transport):
    """One serial port.

    Args:
        port: what `serial.serial_for_url` opens: a device path (/dev/ttyUSB0, a pty's
            /dev/pts/N) or a pyserial URL (rfc2217://HOST:PORT, socket://HOST:PORT,
            loop://, spy:///dev/ttyUSB0 …); `protocol.transport.serial_port` makes it of
            a link URL.
        baud: line rate; a pty ignores it, the writer paces to it all the same.
        heartbeat_s: liveliness heartbeat period.
        chunk_bytes: default transfer chunk size (the link cuts it into pieces again).
        write_timeout_s: a write, or a `publish` waiting for room, that cannot complete in
            this time raises LinkTimeout.
        arq: reliable channels and compact G64 frames (default); False: every message a
            plain MESSAGE frame.
        g64_deadline_s: a G64 request not on its way this long after `publish` is dropped.
        piece_bytes: content bytes per DATA frame.
        retransmit_s: the first ARQ retransmission timeout (then adapted to the round trip).
    """

    def __init__(
        self,
        port: str,
        baud: int = DEFAULT_BAUD,
        *,
        heartbeat_s: float = DEFAULT_HEARTBEAT_S,
        chunk_bytes: int = 1024,
        write_timeout_s: float = 5.0,
        arq: bool = True,
        g64_deadline_s: float = DEFAULT_G64_DEADLINE_S,
        piece_bytes: int = DEFAULT_PIECE_BYTES,
        retransmit_s: float = DEFAULT_RETRANSMIT_S,
    ) -> None:
        if baud <= 0 or heartbeat_s <= 0 or chunk_bytes < 1 or g64_deadline_s <= 0:
            raise ValueError("baud, heartbeat_s, chunk_bytes and g64_deadline_s must be positive")
        super().__init__()
        self.port = port
        self.baud = baud
        self.heartbeat_s = heartbeat_s
        self.chunk_bytes = chunk_bytes
        self.write_timeout_s = write_timeout_s
        self.arq = arq
        self.g64_deadline_s = g64_deadline_s
        self.piece_bytes = piece_bytes
        self.retransmit_s = retransmit_s
        self.url = port if "://" in port else f"serial://{port}?baud={baud}"
        self.decoder = FrameDecoder(MAX_FRAME_BYTES, self.stats)
        self.link = self._new_link()
        self._serial: serial.SerialBase | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._reader: asyncio.Task[None] | None = None
        self._writer: asyncio.Task[None] | None = None
        self._failure: TransportError | None = None
        self._wake = asyncio.Event()
        self._progress = asyncio.Event()
        self._urgent: deque[_Urgent] = deque()
        self._telemetry: dict[str, bytes] = {}
        self._plain: deque[bytes] = deque()  # arq=False: the reliable classes, unacknowledged
        self._line_free_s = -math.inf
        self._routes = LocalRoutes()
        self._alive: dict[str, float] = {}  # token key → loop time of its last heartbeat

    def _new_link(self) -> _Link:
        stats = LinkStats()
        return _Link(
            stats,
            tuple(  # type: ignore[arg-type]
                ArqSender(self.piece_bytes, stats, retransmit_s=self.retransmit_s)
                for _ in (CONTROL, BULK)
            ),
            tuple(ArqReceiver(MAX_FRAME_BYTES, stats) for _ in (CONTROL, BULK)),  # type: ignore[arg-type]
        )

    async def open(self) -> None:
        """Open the port (off the loop) and start the reader and writer tasks."""
        if self._serial is not None:
            return
        loop = asyncio.get_running_loop()
        executor = ThreadPoolExecutor(
            max_workers=2, thread_name_prefix=f"serial{re.sub(r'[^A-Za-z0-9]+', '-', self.port)}"
        )
        try:
            self._serial = await loop.run_in_executor(executor, self._open_port)
        except (serial.SerialException, OSError, ValueError) as err:
            executor.shutdown(wait=False)
            raise TransportError(f"{self.url}: cannot open: {err}") from err
        self._executor = executor
        self._failure = None
        self.link = self._new_link()
        self._urgent.clear()
        self._telemetry.clear()
        self._plain.clear()
        self._reader = asyncio.create_task(self._read_loop(), name=f"serial.read[{self.port}]")
        self._writer = asyncio.create_task(self._write_loop(), name=f"serial.write[{self.port}]")
        log.info("serial %s open at %d baud (arq %s)", self.port, self.baud, self.arq)

    def _open_port(self) -> serial.SerialBase:
        """The port `self.port` names, open (blocking: on this transport's executor).

        pyserial's rfc2217 client has no write timeout (its `open` raises
        NotImplementedError for one): such a port is opened without, so a port server that
        stops reading stalls the writer thread, and a `publish` waiting for room or for its
        urgent frame still gives up after `write_timeout_s`.
        """
        port = serial.serial_for_url(
            self.port,
            self.baud,
            timeout=READ_TIMEOUT_S,
            write_timeout=self.write_timeout_s,
            do_not_open=True,
        )
        try:
            port.open()
        except NotImplementedError:
            log.info("serial %s: no write timeout on this kind of port", self.port)
            port.write_timeout = None
            port.open()
        return port

    async def close(self) -> None:
        """Flush briefly, stop the reader and writer, close the port (off the loop); idempotent."""
        if self._serial is None:
            return
        with suppress(TimeoutError):
            async with asyncio.timeout(CLOSE_FLUSH_S):
                while self._failure is None and not self._flushed():
                    self._progress.clear()
                    await self._progress.wait()
        port, self._serial = self._serial, None
        for task in (self._reader, self._writer):
            if task is not None:
                task.cancel()
        await asyncio.gather(
            *(t for t in (self._reader, self._writer) if t is not None), return_exceptions=True
        )
        for item in self._urgent:
            if item.written is not None and not item.written.done():
                item.written.set_exception(LinkClosed(self.url))
        executor, self._executor = self._executor, None
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(executor, port.close)
        if executor is not None:
            await asyncio.to_thread(executor.shutdown)
        self._end_channels()
        log.info("serial %s closed", self.port)

    def _flushed(self) -> bool:
        if self._urgent or self._telemetry or self._plain:
            return False
        return all(s.idle for s in self.link.senders)  # unsynchronised: wait for the far end

    def _port(self) -> serial.SerialBase:
        if self._serial is None:
            raise LinkClosed(self.url)
        if self._failure is not None:
            raise self._failure
        return self._serial

    # ------------------------------------------------------------------ sending

    def _line_s(self, n_bytes: int) -> float:
        return n_bytes * BITS_PER_BYTE / self.baud

    async def publish(self, key: str, payload: bytes) -> None:
        """Queue one message for the line by its class (module docstring).

        Returns once it is queued; a reliable message waits for room (at most
        `MAX_PENDING_BYTES` unacknowledged per channel) up to `write_timeout_s`.

        Raises:
            ValueError: the key is not a workcell message key.
            LinkTimeout: no room for a reliable message in time (the far end is not acknowledging).
            LinkClosed: the port is closed or lost.
        """
        content = message_content(key, payload)
        self._port()
        code = parse(key).code
        if code in G64_CODES:
            compact = frame((self.arq and g64_content(key, payload)) or content)
            if code is Code.G64_REQUEST:  # a reply is only late: the client drops it if so
                deadline_s = asyncio.get_running_loop().time() + self.g64_deadline_s
                self._queue_urgent(_Urgent(compact, deadline_s))
            else:
                self._queue_urgent(_Urgent(compact))
        elif code in TELEMETRY_CODES:
            if self._telemetry.pop(key, None) is not None:
                self.link.stats.superseded += 1
            self._telemetry[key] = frame(content)
        elif self.arq:
            sender = self.link.senders[BULK if code in BULK_CODES else CONTROL]
            await self._room(lambda: sender.idle or sender.pending_bytes < MAX_PENDING_BYTES)
            sender.push(content)
        else:
            await self._room(lambda: sum(map(len, self._plain)) < MAX_PENDING_BYTES)
            self._plain.append(frame(content))
        self.stats.sent += 1
        self._wake.set()

    def _queue_urgent(self, item: _Urgent) -> None:
        """Bounded: a line that cannot write (a stalled port) loses its oldest urgent frame."""
        if len(self._urgent) >= MAX_URGENT_FRAMES:
            oldest = self._urgent.popleft()
            if oldest.written is not None and not oldest.written.done():
                oldest.written.set_exception(LinkTimeout(f"write to {self.port}", 0.0))
            self._rejected(
                "urgent-overflow", "urgent frames pile up (port stalled): oldest dropped"
            )
        self._urgent.append(item)

    async def _room(self, has_room: Callable[[], bool]) -> None:
        try:
            async with asyncio.timeout(self.write_timeout_s):
                while not has_room():
                    self._port()
                    self._progress.clear()
                    await self._progress.wait()
        except TimeoutError:
            raise LinkTimeout(f"room on {self.port}", self.write_timeout_s) from None

    async def _send_urgent(self, wire: bytes, *, wait: bool) -> None:
        """A link frame ahead of everything paced; `wait`: until written (or failed)."""
        self._port()
        written = asyncio.get_running_loop().create_future() if wait else None
        self._queue_urgent(_Urgent(wire, written=written))
        self._wake.set()
        if written is not None:
            try:
                async with asyncio.timeout(self.write_timeout_s):
                    await written
            except TimeoutError:
                raise LinkTimeout(f"write to {self.port}", self.write_timeout_s) from None

    async def _write_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            self._wake.clear()
            now = loop.time()
            item = self._take_urgent(now)
            if item is None:
                lead_s = self._line_free_s - PACING_LEAD_S - now
                if lead_s > 0:
                    await self._sleep(lead_s)
                    continue
                wire = self._take_paced(now)
                item = None if wire is None else _Urgent(wire)
            if item is None:
                await self._sleep(self._next_timer_s(now))
                continue
            try:
                await self._transmit(item.wire)
            except TransportError as err:
                if item.written is not None and not item.written.done():
                    item.written.set_exception(err)
                if isinstance(err, LinkClosed):
                    self._failure = err
                    self._progress.set()
                    log.error("serial %s: write failed: %s", self.port, err)
                    return
                log.warning("serial %s: %s; frame dropped", self.port, err)
                continue
            if item.written is not None and not item.written.done():
                item.written.set_result(None)
            self._progress.set()

    async def _sleep(self, timeout_s: float) -> None:
        with suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await self._wake.wait()

    async def _transmit(self, wire: bytes) -> None:
        port = self._serial
        if port is None:
            raise LinkClosed(self.url)
        loop = asyncio.get_running_loop()
        self._line_free_s = max(loop.time(), self._line_free_s) + self._line_s(len(wire))
        try:
            await loop.run_in_executor(self._executor, port.write, wire)
        except serial.SerialTimeoutException as err:
            raise LinkTimeout(f"write to {self.port}", self.write_timeout_s) from err
        except (serial.SerialException, OSError) as err:
            raise LinkClosed(self.url) from err

    def _finish_s(self, now: float, n_bytes: int) -> float:
        """When a frame of `n_bytes` handed over now would have left the line."""
        return max(now, self._line_free_s) + self._line_s(n_bytes)

    def _take_urgent(self, now: float) -> _Urgent | None:
        """G64 cycles and heartbeats first (a request that cannot start on the line by its
        deadline is dropped), then the link's own SYNC, SYNC-ACK and ACK frames."""
        link = self.link
        while self._urgent:
            item = self._urgent.popleft()
            if max(now, self._line_free_s) <= item.deadline_s:
                return item
            link.stats.late_dropped += 1
            self._rejected("g64-late", "a G64 request would go out past its deadline: dropped")
        if not self.arq:
            return None
        if link.sync_ack_due is not None:
            epoch, link.sync_ack_due = link.sync_ack_due, None
            return _Urgent(frame(sync_content(epoch, ack=True)))
        if not link.synced and now >= link.next_sync_s:
            link.next_sync_s = now + SYNC_INTERVAL_S
            link.stats.syncs_sent += 1
            return _Urgent(frame(sync_content(link.epoch)))
        if link.acks_due:
            channel = link.acks_due.pop()
            link.stats.acks_sent += 1
            return _Urgent(frame(ack_content(channel, *link.receivers[channel].ack())))
        return None

    def _take_paced(self, now: float) -> bytes | None:
        link = self.link
        control, bulk = link.senders
        if self.arq and link.synced:
            wire = self._piece(CONTROL, control, now)
            if wire is not None:
                return wire
        if self._telemetry:
            first = next(iter(self._telemetry))
            return self._telemetry.pop(first)
        if self.arq and link.synced:
            return self._piece(BULK, bulk, now)
        return self._plain.popleft() if self._plain else None

    def _piece(self, channel: int, sender: ArqSender, now: float) -> bytes | None:
        piece = sender.next_piece(now)
        if piece is None:
            return None
        wire = frame(data_content(channel, piece.seq, piece.last, piece.data))
        sender.sent(piece, self._finish_s(now, len(wire)))
        return wire

    def _next_timer_s(self, now: float) -> float:
        times = [now + IDLE_WAKE_S]
        if self.arq:
            if not self.link.synced:
                times.append(self.link.next_sync_s)
            else:
                times += [t for s in self.link.senders if (t := s.next_timeout_s()) is not None]
        return max(0.0, min(times) - now)

    # ---------------------------------------------------------------- receiving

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
                self._failure = LinkClosed(self.url)
                self._progress.set()
                self._end_channels()
                return
            if data:
                for content in self.decoder.feed(data):
                    self._dispatch(content)
            self._expire(loop.time())

    def _dispatch(self, content: bytes) -> None:
        try:
            parsed = parse_content(content)
        except DecodeError as err:
            self._rejected("layout", err)
            return
        if isinstance(parsed, MessageFrame):
            self._deliver(parsed)
        elif isinstance(parsed, LivelinessFrame):
            self._heard(parsed)
        elif not self.arq:
            self.stats.reject("arq-off")
        elif isinstance(parsed, DataFrame):
            self._on_data(parsed)
        elif isinstance(parsed, AckFrame):
            self._on_ack(parsed)
        else:
            self._on_sync(parsed)

    def _rejected(self, reason: str, detail: object) -> None:
        """Count a dropped frame; log it when its count is a power of two (no flood on noise)."""
        self.stats.reject(reason)
        n = self.stats.reasons[reason]
        if n & (n - 1) == 0:
            log.warning("serial %s: %s (%s, %d so far)", self.port, detail, reason, n)

    def _deliver(self, message: MessageFrame) -> None:
        self._routes.deliver(Sample(str(message.key), message.payload))

    def _on_data(self, data: DataFrame) -> None:
        link = self.link
        if data.channel not in (CONTROL, BULK):
            self.stats.reject("channel")
            return
        if not link.synced:
            link.stats.unsynced += 1
            return
        contents = link.receivers[data.channel].accept(data.seq, data.last, data.piece)
        link.acks_due.add(data.channel)
        self._wake.set()
        for content in contents or ():
            try:
                if content[0] not in MESSAGE_TYPES:
                    raise DecodeError(f"DATA carries a frame of type {content[0]:#04x}")
                parsed = parse_content(content)
            except (DecodeError, IndexError) as err:
                self._rejected("layout", err)
                continue
            assert isinstance(parsed, MessageFrame)
            self._deliver(parsed)

    def _on_ack(self, ack: AckFrame) -> None:
        link = self.link
        if ack.channel not in (CONTROL, BULK):
            self.stats.reject("channel")
            return
        now = asyncio.get_running_loop().time()
        if link.synced and link.senders[ack.channel].on_ack(ack.next_seq, ack.received, now):
            self._progress.set()
            self._wake.set()

    def _on_sync(self, sync: SyncFrame) -> None:
        link = self.link
        if sync.ack:
            if sync.epoch == link.epoch and not link.synced:
                link.synced = True
                log.info("serial %s: link synchronised", self.port)
                self._wake.set()
            return
        if sync.epoch != link.peer_epoch:
            if link.peer_epoch is not None:
                link.stats.resets += 1
                log.info("serial %s: the far end restarted; numbering from 0 again", self.port)
            link.peer_epoch = sync.epoch
            link.reset_numbering()
            self._progress.set()
            if not link.synced:
                link.next_sync_s = -math.inf  # it is there now: announce ourselves at once
        link.sync_ack_due = sync.epoch
        self._wake.set()

    def _heard(self, beat: LivelinessFrame) -> None:
        was_alive = beat.key in self._alive
        if beat.alive:
            self._alive[beat.key] = asyncio.get_running_loop().time()
        else:
            self._alive.pop(beat.key, None)
        if was_alive != beat.alive:
            self._routes.notify(beat.key, beat.alive)

    def _expire(self, now: float) -> None:
        limit = now - MISSED_HEARTBEATS * self.heartbeat_s
        for k in [k for k, seen in self._alive.items() if seen < limit]:
            del self._alive[k]
            log.warning("serial %s: %s missed %d heartbeats", self.port, k, MISSED_HEARTBEATS)
            self._routes.notify(k, False)

    @asynccontextmanager
    async def _route(self, subscription: Subscription) -> AsyncIterator[None]:
        """Deliver the messages received whose key `subscription` wants."""
        self._port()
        with self._routes.route(subscription):
            yield

    @asynccontextmanager
    async def liveliness_token(self, keyexpr: str) -> AsyncIterator[None]:
        """Send heartbeats for `keyexpr` until the context exits, then a goodbye."""
        beat = frame(liveliness_content(keyexpr, True))

        async def heartbeat() -> None:
            while True:
                with suppress(TransportError):  # a dead line: keep trying, the far end times us out
                    await self._send_urgent(beat, wait=False)
                await asyncio.sleep(self.heartbeat_s)

        task = asyncio.create_task(heartbeat(), name=f"serial.heartbeat[{keyexpr}]")
        try:
            yield
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            if self._serial is not None:
                with suppress(TransportError):
                    await self._send_urgent(frame(liveliness_content(keyexpr, False)), wait=True)

    @asynccontextmanager
    async def _route_liveliness(self, watch: LivelinessWatch) -> AsyncIterator[None]:
        """Report heartbeating tokens: those alive now first, then changes."""
        self._port()
        with self._routes.watch(watch, self._alive):
            yield


class LineMonitor:
    """A passive tap on a cable: the messages crossing it each way, as the far ends get them.

    Feed it what a relay carries (`feed(way, data)`); it decodes the frames, reassembles
    the reliable channels' pieces (a repeat is dropped as the receiver drops it) and
    turns compact G64 frames back into messages.  A SYNC with a new epoch either way means
    an end restarted, so both ways' numbering starts again.  It cannot see which frames
    the receiver threw away (before it synchronised): a monitor, not a referee.
    """

    def __init__(self) -> None:
        self.stats = LinkStats()
        self._decoders: dict[str, FrameDecoder] = {}
        self._receivers: dict[tuple[str, int], ArqReceiver] = {}
        self._epochs: dict[str, int] = {}

    def feed(self, way: str, data: bytes) -> list[MessageFrame]:
        """The messages completed by `data`, relayed in direction `way` (any label)."""
        decoder = self._decoders.setdefault(way, FrameDecoder(MAX_FRAME_BYTES))
        out: list[MessageFrame] = []
        for content in decoder.feed(data):
            try:
                self._take(way, parse_content(content), out)
            except DecodeError as err:
                log.debug("line monitor %s: undecodable frame: %s", way, err)
        return out

    def _take(self, way: str, parsed: Frame, out: list[MessageFrame]) -> None:
        if isinstance(parsed, MessageFrame):
            out.append(parsed)
        elif isinstance(parsed, SyncFrame) and not parsed.ack:
            if self._epochs.get(way) != parsed.epoch:
                self._epochs[way] = parsed.epoch
                for receiver in self._receivers.values():
                    receiver.reset()
        elif isinstance(parsed, DataFrame):
            key = (way, parsed.channel)
            if key not in self._receivers:
                self._receivers[key] = ArqReceiver(MAX_FRAME_BYTES, self.stats)
            for content in self._receivers[key].accept(parsed.seq, parsed.last, parsed.piece) or ():
                if content and content[0] in MESSAGE_TYPES:
                    inner = parse_content(content)
                    assert isinstance(inner, MessageFrame)
                    out.append(inner)
