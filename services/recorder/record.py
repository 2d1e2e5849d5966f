"""Record every message of a cell as MCAP: the bus side on the loop, the file on a thread.

    bus (observer) ──▶ record loop ──▶ bounded queue ──▶ writer thread ──▶ RUN.mcap
    workcell/<cell>/**   (key, payload,   (drops are        decode, derive views,
    liveliness tokens     receive time)    counted)          mcap.writer.Writer

The loop does nothing but stamp each sample with its receive time and hand it over
(`RecordingSink.offer`, never blocking: a full queue drops and counts); decoding, the
derived JSON views, compression and every file write happen on the writer thread, so a
40 kB camera frame or a slow disk never stalls the loop.  `recording()` opens the file
and finishes it (the MCAP summary and index) on the way out, whether the recording ended
by a signal, `--duration` or an error.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import queue
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final

from mcap.writer import CompressionType, Writer

from protocol.bus import Bus, MessageGuard
from protocol.codec import decode
from protocol.codes import Code
from protocol.errors import DecodeError
from protocol.keys import ANY, Key, alive, everything, parse, parse_alive
from protocol.messages import CONTENT_BLOCKED, CONTENT_TRAJECTORY, Message
from protocol.runtime import Shutdown, bus_config_from_args, open_bus, wait_for_signals
from protocol.transfer import TransferReceiver, decode_blocked, decode_locus
from services.recorder.schemas import (
    DERIVED,
    DERIVED_SCHEMAS,
    JSON_ENCODING,
    KIND,
    SCHEMA_ENCODING,
    WIRE,
    WIRE_ENCODING,
    View,
    event_view,
    message_time_ns,
    message_views,
    path_view,
    time_field,
    wire_schema,
    wire_schema_name,
    world_view,
)

log = logging.getLogger(__name__)

BUS_PARTY: Final = "operator"
"""Who the recorder is on the bus (it never sends); to the router it is the read-only
`observer` (`BusConfig.as_observer`), as `workcell watch` and the monitor are."""

QUEUE_SIZE: Final = 4096
"""Samples waiting for the writer thread: ~8 s of the whole cell's traffic (~500 messages a
second, most of them the 100 Hz G64 cycles each way); at most ~160 MB even if all were
camera frames.  A disk that stalls longer loses samples, counted, not the loop."""

SUBSCRIPTION_SIZE: Final = 4096
"""The bus subscription's own bound (the loop empties it into the queue at once)."""

DECODED: Final = frozenset(
    {code for code in Code if time_field(code) is not None}
    | {Code.START_OF_FILE, Code.BLOCKED, Code.TRAJECTORY, Code.END_OF_FILE}
    | {Code.ENVIRONMENT_CHANGED, Code.ALL_CLEAR}
) - {Code.MOTOR_CURRENTS}
"""What the writer decodes: messages with a derived view or a time of their own.  The rest
(G64 bus cycles, tasks …) and MOTOR-CURRENTS (big batches, and its t0 is its first
sample's time, not when it was sent) are written as they came, never decoded."""


@dataclass(slots=True)
class RecordingStats:
    """What a recording holds and what it lost."""

    messages: int = 0
    """Wire messages written."""
    views: int = 0
    """Derived JSON messages written."""
    dropped: int = 0
    """Samples lost because the writer thread fell behind (queue full)."""
    undecodable: int = 0
    """Wire messages that did not decode: written as they came, without a view."""
    per_key: dict[str, int] = field(default_factory=dict)
    """Wire messages by key."""
    per_view: dict[str, int] = field(default_factory=dict)
    """Derived messages by topic."""


class RecordingWriter:
    """Writes wire messages and their derived views into one MCAP stream (not thread-safe:
    the writer thread owns it).

    Args:
        stream: a binary stream open for writing; `finish` does not close it.
        cell: the recorded cell (derived topics are `/<cell>/…`).
    """

    def __init__(self, stream: IO[bytes], cell: str) -> None:
        self.cell = cell
        self.stats = RecordingStats()
        self._writer = Writer(stream, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="workcell recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequences: dict[int, int] = {}
        self._worlds = TransferReceiver(CONTENT_BLOCKED)
        self._paths = TransferReceiver(CONTENT_TRAJECTORY)
        self.guard = MessageGuard("recorder")
        """Counts and logs (rate-limited) a derived view that raised; the wire record goes on."""

    def _schema_id(self, name: str, schema: object) -> int:
        if name not in self._schemas:
            data = json.dumps(schema, separators=(",", ":")).encode()
            self._schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, data)
        return self._schemas[name]

    def _channel_id(self, topic: str, encoding: str, schema_id: int, kind: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic, encoding, schema_id, metadata={KIND: kind}
            )
        return self._channels[topic]

    def _add(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int) -> None:
        sequence = self._sequences.get(channel_id, 0)
        self._sequences[channel_id] = sequence + 1
        self._writer.add_message(channel_id, log_time_ns, data, publish_time_ns, sequence)

    def write_wire(self, keyexpr: str, payload: bytes, log_time_ns: int) -> None:
        """One message as it travelled on `keyexpr`, and its derived views."""
        try:
            k: Key | None = parse(keyexpr)
        except DecodeError:
            k = None  # not a catalogued key: kept as it came, schemaless
        msg = self._decode(k, payload) if k is not None and k.code in DECODED else None
        schema_id = self._schema_id(wire_schema_name(k.code), wire_schema(k.code)) if k else 0
        channel_id = self._channel_id(keyexpr, WIRE_ENCODING, schema_id, WIRE)
        own_time = message_time_ns(msg) if msg is not None else None
        self._add(channel_id, log_time_ns, payload, own_time or log_time_ns)
        self.stats.messages += 1
        self.stats.per_key[keyexpr] = self.stats.per_key.get(keyexpr, 0) + 1
        if k is not None and msg is not None:
            with self.guard(k):  # a view that fails costs that view, never the recording
                for view in self._views(k, msg, own_time or log_time_ns):
                    self.write_view(view, log_time_ns)

    def write_view(self, view: View, log_time_ns: int) -> None:
        """One derived JSON message."""
        schema_id = self._schema_id(view.schema, DERIVED_SCHEMAS[view.schema])
        channel_id = self._channel_id(view.topic, JSON_ENCODING, schema_id, DERIVED)
        data = json.dumps(view.value, separators=(",", ":"), allow_nan=False).encode()
        self._add(channel_id, log_time_ns, data, log_time_ns)
        self.stats.views += 1
        self.stats.per_view[view.topic] = self.stats.per_view.get(view.topic, 0) + 1

    def write_liveliness(self, token: str, is_alive: bool, log_time_ns: int) -> None:
        """A liveliness token appearing or going, on `/<cell>/alive`."""
        try:
            _, party = parse_alive(token)
        except DecodeError:
            party = token
        kind = "alive" if is_alive else "gone"
        self.write_view(event_view(self.cell, "alive", party, kind, {}, log_time_ns), log_time_ns)

    def _decode(self, k: Key, payload: bytes) -> Message | None:
        try:
            return decode(payload, expected=k.code)
        except DecodeError as err:
            self.stats.undecodable += 1
            n = self.stats.undecodable
            if n & (n - 1) == 0:  # 1, 2, 4 …: visible, never a flood
                log.warning("undecodable %s, recorded as it came (%d so far): %s", k, n, err)
            return None

    def _views(self, k: Key, msg: Message, t_ns: int) -> list[View]:
        if k.code not in (Code.START_OF_FILE, Code.BLOCKED, Code.TRAJECTORY, Code.END_OF_FILE):
            return message_views(self.cell, k.sender, msg, t_ns)
        transfer_id = int(getattr(msg, "transfer_id", 0))
        if (k.sender, k.recipient) == ("vision", "planner"):
            body = self._worlds.offer(msg, k.sender)
            if body is not None:
                if not body:  # start-of-file straight after end-of-file: no obstacles (§3.4)
                    return [world_view(self.cell, transfer_id, 0.0, None, t_ns)]
                try:
                    step_deg, units = decode_blocked(body)
                except DecodeError as err:
                    log.warning("vision's world %d does not decode: %s", transfer_id, err)
                    return []
                return [world_view(self.cell, transfer_id, step_deg, units, t_ns)]
        elif (k.sender, k.recipient) == ("planner", "controller"):
            body = self._paths.offer(msg, k.sender)
            if body:
                try:
                    return [path_view(self.cell, decode_locus(body), t_ns)]
                except DecodeError as err:
                    log.warning("planner's locus %d does not decode: %s", transfer_id, err)
        return []

    def finish(self) -> None:
        """Write the summary and index (the file is readable, seekable, complete)."""
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated


Item = tuple[str, bytes | bool, int]
"""What the loop hands the writer thread: (key, payload, receive time in ns), or (liveliness
token, alive, ns)."""


class RecordingSink:
    """A `RecordingWriter` on a thread of its own, fed through a bounded queue.

    Args:
        path: the MCAP file to write (replaced if it exists).
        cell: the recorded cell.
        queue_size: samples that may wait for the thread before new ones are dropped.
    """

    def __init__(self, path: Path, cell: str, queue_size: int = QUEUE_SIZE) -> None:
        self.path = path
        self.cell = cell
        self._queue: queue.Queue[Item | None] = queue.Queue(maxsize=queue_size)  # None: the end
        self._thread: threading.Thread | None = None
        self._stream: IO[bytes] | None = None
        self._writer: RecordingWriter | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._failed: asyncio.Event | None = None
        self.error: BaseException | None = None
        self.dropped = 0

    @property
    def stats(self) -> RecordingStats:
        """The writer's counts (read them after `finish`; live values are approximate)."""
        stats = self._writer.stats if self._writer is not None else RecordingStats()
        stats.dropped = self.dropped
        return stats

    def start(self) -> None:
        """Open the file, write its header, start the thread (blocking: run it in a thread)."""
        self._stream = self.path.open("wb")
        try:
            self._writer = RecordingWriter(self._stream, self.cell)
        except BaseException:
            self._stream.close()
            raise
        self._thread = threading.Thread(target=self._work, name="recorder.writer", daemon=True)
        self._thread.start()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Let `wait_failed` on `loop` learn of a writer failure."""
        self._loop = loop
        self._failed = asyncio.Event()

    def offer(self, item: Item) -> None:
        """Queue (key, payload, receive ns) or (token, alive, ns); never blocks: when the
        writer is behind, the sample is dropped and counted."""
        if self.error is not None:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            if self.dropped & (self.dropped - 1) == 0:
                log.warning("recorder: writer behind, %d samples dropped so far", self.dropped)

    async def wait_failed(self) -> None:
        """Return only by raising the writer thread's error (an OSError: disk full …)."""
        assert self._failed is not None, "bind() first"
        await self._failed.wait()
        assert self.error is not None
        raise self.error

    def _work(self) -> None:
        assert self._writer is not None
        try:
            while (item := self._queue.get()) is not None:
                what, data, t_ns = item
                if isinstance(data, bool):
                    self._writer.write_liveliness(what, data, t_ns)
                else:
                    self._writer.write_wire(what, data, t_ns)
        except Exception as err:  # the file is broken: say so on the loop, stop writing
            self.error = err
            if self._loop is not None and self._failed is not None:
                self._loop.call_soon_threadsafe(self._failed.set)

    def finish(self) -> None:
        """Drain the queue, write the summary, close the file (blocking: run it in a thread).

        Raises:
            OSError: the file could not be written (the thread's error, if it had one).
        """
        if self._thread is not None:
            if self.error is None:
                self._queue.put(None)
            self._thread.join()
        try:
            if self.error is None and self._writer is not None:
                self._writer.finish()
        finally:
            if self._stream is not None:
                self._stream.close()
        if self.error is not None:
            raise self.error


@asynccontextmanager
async def recording(
    path: Path, cell: str, queue_size: int = QUEUE_SIZE
) -> AsyncIterator[RecordingSink]:
    """A `RecordingSink` writing `path`, finished (summary, index, closed) on exit."""
    sink = RecordingSink(path, cell, queue_size)
    sink.bind(asyncio.get_running_loop())
    await asyncio.to_thread(sink.start)
    try:
        yield sink
    finally:
        await asyncio.to_thread(sink.finish)


async def record_traffic(bus: Bus, sink: RecordingSink, on_ready: str | None = None) -> None:
    """Hand every sample of the bus's cell to `sink`, stamped with its receive time.

    Args:
        bus: the (observer's) session; only its default transport is heard.
        sink: where the samples go.
        on_ready: printed once the subscription is declared (the line tests wait for).
    """
    async with bus.transport.subscribe(everything(bus.cell), maxsize=SUBSCRIPTION_SIZE) as samples:
        if on_ready is not None:
            print(on_ready, flush=True)
        async for sample in samples:
            sink.offer((sample.key, sample.payload, time.time_ns()))


async def record_liveliness(bus: Bus, sink: RecordingSink) -> None:
    """Hand every liveliness change of the cell's parties to `sink`."""
    async with bus.transport.watch_liveliness(alive(bus.cell, ANY)) as changes:
        async for token, is_alive in changes:
            sink.offer((token, is_alive, time.time_ns()))


async def _stop_after(duration_s: float) -> None:
    await asyncio.sleep(duration_s)
    log.info("recorded for %g s", duration_s)
    raise Shutdown()


async def run(args: argparse.Namespace) -> RecordingStats:
    """`workcell record`: record until SIGINT/SIGTERM or `--duration`; the file's counts."""
    config = bus_config_from_args(args).as_observer()
    async with (  # the file first: a bad --out is said at once, not after joining the bus
        recording(args.out, config.cell) as sink,
        open_bus(config, BUS_PARTY) as bus,
    ):
        ready = f"recording {everything(bus.cell)} to {args.out}"
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="recorder.signals")
                tg.create_task(record_traffic(bus, sink, ready), name="recorder.traffic")
                tg.create_task(record_liveliness(bus, sink), name="recorder.alive")
                tg.create_task(sink.wait_failed(), name="recorder.writer")
                if args.duration is not None:
                    tg.create_task(_stop_after(args.duration), name="recorder.duration")
        except* Shutdown:
            pass
    stats = sink.stats
    print(
        f"recorded {stats.messages} messages on {len(stats.per_key)} keys to {args.out}"
        f" ({stats.views} derived, {stats.dropped} dropped, {stats.undecodable} undecodable)",
        flush=True,
    )
    return stats
