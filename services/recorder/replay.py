"""Put a recording's wire messages back onto a bus, as their senders, at the recorded timing.

Each recorded sender is a session of its own, logged in as that party with the cell's
credentials (`BusConfig.credentials_for`, as `workcell up`'s daemons are), so a guarded
router lets each replayed message through exactly as it let the original: vision's
BLOCKED transfer arrives from `vision`, the controller's STATE from `controller`.  The
payload is the recorded bytes, unchanged; the key is rebuilt with the replaying bus's
`--cell` (so a run recorded on `rm501` can be replayed into a test cell).

Only wire channels are replayed (`schemas.KIND` "wire"), in receive-time order, never
the derived JSON views.  G64 bus cycles are never replayed: they are one closed-loop
exchange with a live register map, and replayed DAC writes would drive an arm open-loop.

The file is read on a worker thread, a batch at a time; the loop only sleeps until each
message is due and publishes it.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from collections.abc import Iterator, Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Final

from mcap.reader import McapReader, make_reader

from protocol.bus import Bus
from protocol.codes import PARTIES, Code
from protocol.errors import DecodeError, LinkTimeout, WorkcellError
from protocol.keys import Key, key, parse
from protocol.runtime import (
    BusConfig,
    Shutdown,
    bus_config_from_args,
    open_bus,
    wait_for_signals,
)
from services.recorder.schemas import KIND, WIRE

log = logging.getLogger(__name__)

NEVER_REPLAYED: Final = frozenset({Code.G64_REQUEST, Code.G64_REPLY})
"""Bus cycles with a live register map: meaningless replayed, and unsafe (DAC writes)."""
REPLAYED: Final = frozenset(Code) - NEVER_REPLAYED

BATCH: Final = 256
"""Messages read from the file per trip to the worker thread."""

MATCH_WAIT_S: Final = 2.0
"""How long the replay waits, in all, for subscribers of the keys it will put (a fresh
session learns the router's routes within milliseconds; a put before that is lost)."""


class BadRecording(WorkcellError):
    """A file that is not a readable, finished MCAP recording (truncated, garbage)."""

    def __init__(self, path: Path, why: str) -> None:
        self.path = path
        self.why = why
        super().__init__(f"{path}: not a readable MCAP recording ({why})")


@dataclass(frozen=True, slots=True)
class WireMessage:
    """One recorded wire message: when it was received, its key, its payload."""

    log_time_ns: int
    key: Key
    payload: bytes


@dataclass(slots=True)
class ReplayStats:
    """What a replay sent, by sender."""

    sent: dict[str, int] = field(default_factory=dict)
    unmatched: list[str] = field(default_factory=list)
    """Keys nobody subscribed to when the replay started."""

    @property
    def total(self) -> int:
        """Messages sent in all."""
        return sum(self.sent.values())


def parse_parties(text: str) -> frozenset[str]:
    """`vision,planner` → {"vision", "planner"}.

    Raises:
        ValueError: an empty list or a name that is not a party.
    """
    parties = frozenset(p.strip() for p in text.split(",") if p.strip())
    unknown = sorted(parties - set(PARTIES))
    if not parties or unknown:
        raise ValueError(
            f"--only wants parties from {', '.join(PARTIES)}, got {text!r}"
            + (f" ({', '.join(unknown)} unknown)" if unknown else "")
        )
    return parties


class Recording:
    """A finished MCAP recording, open for reading (blocking calls: use a worker thread).

    Args:
        path: the file.

    Raises:
        OSError: it cannot be opened.
        BadRecording: it is not a finished MCAP file (no summary: truncated, or garbage).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stream: IO[bytes] = path.open("rb")
        try:
            self._reader: McapReader = make_reader(self._stream)
            summary = self._reader.get_summary()
        except Exception as err:  # a parser of untrusted bytes: any failure is the file's
            self._stream.close()
            raise BadRecording(path, f"{type(err).__name__}: {err}") from err
        if summary is None:
            self._stream.close()
            raise BadRecording(path, "no summary: the recorder did not finish it")
        self.wire_topics: dict[str, Key] = {}
        """Each wire channel's topic (a workcell key) and the key parsed."""
        for channel in summary.channels.values():
            if channel.metadata.get(KIND) != WIRE:
                continue
            try:
                self.wire_topics[channel.topic] = parse(channel.topic)
            except DecodeError:
                log.warning("%s: channel %r is not a workcell key: skipped", path, channel.topic)

    def close(self) -> None:
        """Close the file."""
        self._stream.close()

    def senders(self) -> frozenset[str]:
        """The parties whose messages the recording holds (replayable channels only)."""
        return frozenset(
            k.sender for k in self.wire_topics.values() if k.code not in NEVER_REPLAYED
        )

    def messages(
        self, only: frozenset[str] | None = None, codes: frozenset[Code] = REPLAYED
    ) -> Iterator[WireMessage]:
        """The wire messages of `codes` in receive-time order (of `only`'s senders; None: all).

        Raises:
            BadRecording: a chunk does not read (corrupt inside).
        """
        topics = [
            topic
            for topic, k in self.wire_topics.items()
            if k.code in codes and (only is None or k.sender in only)
        ]
        if not topics:
            return
        try:
            for _, channel, message in self._reader.iter_messages(topics, log_time_order=True):
                yield WireMessage(message.log_time, self.wire_topics[channel.topic], message.data)
        except Exception as err:  # as in __init__: the file's failure
            raise BadRecording(self.path, f"{type(err).__name__}: {err}") from err


def _next_batch(messages: Iterator[WireMessage], size: int = BATCH) -> list[WireMessage]:
    batch: list[WireMessage] = []
    for message in messages:
        batch.append(message)
        if len(batch) >= size:
            break
    return batch


async def _wait_for_subscribers(
    buses: dict[str, Bus], keys: Sequence[Key], timeout_s: float
) -> list[str]:
    """Wait (`timeout_s`, for all keys at once) until each key has a subscriber; the keys
    that had none by then."""

    async def matched(k: Key) -> str | None:
        try:
            await buses[k.sender].wait_matched(k.recipient, k.code, timeout_s)
        except LinkTimeout:
            return str(k)
        return None

    found = await asyncio.gather(*(matched(k) for k in keys))
    return [k for k in found if k is not None]


async def replay(
    config: BusConfig,
    path: Path,
    *,
    speed: float = 1.0,
    only: frozenset[str] | None = None,
    match_wait_s: float = MATCH_WAIT_S,
    stats: ReplayStats | None = None,
) -> ReplayStats:
    """Replay `path`'s wire messages onto the bus `config` reaches.

    Args:
        config: the bus; each sender logs in as itself (`config.user` must be None).
        path: the recording.
        speed: 2.0 replays twice as fast, 0.5 at half speed.
        only: replay only these senders (None: all).
        match_wait_s: wait up to this long, in all, for subscribers before the first message.
        stats: counts to keep up to date (so an interrupted replay's are known).

    Raises:
        ValueError: `speed` not > 0, or a `--user` (one user cannot be every sender).
        OSError, BadRecording: the file.
        TransportError: a sender's session did not open (its credentials, the router).
    """
    if not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    if config.user is not None:
        raise ValueError("replay logs in as each recorded sender: --user does not apply")
    recording = await asyncio.to_thread(Recording, path)
    stats = stats if stats is not None else ReplayStats()
    try:
        recorded = recording.senders()
        senders = recorded if only is None else recorded & only
        if only is not None and only - recorded:
            log.warning("no messages of %s in %s", ", ".join(sorted(only - recorded)), path)
        keys = sorted(
            {
                replace(k, cell=config.cell)
                for k in recording.wire_topics.values()
                if k.sender in senders and k.code not in NEVER_REPLAYED
            },
            key=str,
        )
        async with AsyncExitStack() as stack:
            buses = {
                party: await stack.enter_async_context(open_bus(config, party))
                for party in sorted(senders)
            }
            stats.unmatched = await _wait_for_subscribers(buses, keys, match_wait_s)
            for unmatched in stats.unmatched:
                log.info("nobody subscribes to %s (yet): its messages may go unheard", unmatched)
            await _play(recording, buses, speed, senders, stats)
    finally:
        recording.close()
    return stats


async def _play(
    recording: Recording,
    buses: dict[str, Bus],
    speed: float,
    senders: frozenset[str],
    stats: ReplayStats,
) -> None:
    """Publish each message when it is due: its offset from the first, divided by `speed`."""
    loop = asyncio.get_running_loop()
    messages = recording.messages(senders)
    first_ns: int | None = None
    start = loop.time()
    while batch := await asyncio.to_thread(_next_batch, messages):
        for message in batch:
            if first_ns is None:
                first_ns, start = message.log_time_ns, loop.time()
            due = start + (message.log_time_ns - first_ns) / 1e9 / speed
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            k = message.key
            bus = buses[k.sender]
            replayed = key(bus.cell, k.sender, k.recipient, k.code)
            await bus.transport.publish(replayed, message.payload)
            stats.sent[k.sender] = stats.sent.get(k.sender, 0) + 1


async def run(args: argparse.Namespace) -> ReplayStats:
    """`workcell replay`: replay the file once (or until SIGINT/SIGTERM); what was sent."""
    only = parse_parties(args.only) if args.only is not None else None
    config = bus_config_from_args(args)
    stats = ReplayStats()

    async def play() -> None:
        await replay(config, args.recording, speed=args.speed, only=only, stats=stats)
        raise Shutdown()

    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(wait_for_signals(), name="replay.signals")
            tg.create_task(play(), name="replay.play")
    except* Shutdown:
        pass
    sent = ", ".join(f"{party} {n}" for party, n in sorted(stats.sent.items())) or "nothing"
    print(f"replayed {stats.total} messages from {args.recording}: {sent}", flush=True)
    return stats
