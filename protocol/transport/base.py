"""The one transport interface.  A transport moves (key, payload bytes) pairs.

Implementations: `memory` (in-process, for tests), `zenoh` (default), `serial`
(framed, CRC-checked, resynchronising).  `protocol.transport.open_transport(url, ...)`
picks one by URL:

    zenoh                      peer mode, multicast scouting on the default config
    zenoh:?connect=tcp/127.0.0.1:7447&mode=client
    serial:///dev/ttyUSB0?baud=115200
    memory://NAME              a named in-process hub

Subscriptions deliver `Sample`s through a bounded asyncio queue; overflow is
counted (`Transport.stats`) and never blocks the producer.

The bookkeeping every link shares lives here, once: `Transport.subscribe` and
`Transport.watch_liveliness` make the bounded channel, track it (so `close` ends
every iteration still waiting on the link) and close it when the context exits; a
link only routes to it (`_route`, `_route_liveliness`).  The links with no router of
their own (memory, serial) match keys in a `LocalRoutes` table.
"""

from __future__ import annotations

import abc
import asyncio
import logging
from collections.abc import AsyncIterator, Callable, Iterable, Iterator
from contextlib import AbstractAsyncContextManager, asynccontextmanager, contextmanager
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

from protocol.errors import LinkClosed, TransportError
from protocol.transport.channel import Channel
from protocol.transport.keyexpr import matches

log = logging.getLogger(__name__)


KeyFilter = Callable[[str], bool]
"""A test on a concrete key; must be cheap and thread-safe (zenoh calls it on its threads)."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One received payload and the concrete key it was published on."""

    key: str
    payload: bytes


@dataclass(slots=True)
class TransportStats:
    """Counters a daemon reports: what was sent, received, dropped and rejected."""

    sent: int = 0
    received: int = 0
    dropped: int = 0
    rejected: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        """Count one rejected input under `reason`."""
        self.rejected += 1
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


@dataclass(frozen=True, slots=True, eq=False)
class Subscription:
    """One subscription as a link routes to it: what it matches and where samples go."""

    keyexpr: str
    accept: KeyFilter | None
    channel: Channel[Sample]

    def accepts(self, key: str) -> bool:
        """The `accept` filter alone (zenoh has matched `keyexpr` already)."""
        return self.accept is None or self.accept(key)

    def wants(self, key: str) -> bool:
        """Does a sample on the concrete `key` belong here (key-expression and filter)?"""
        return matches(self.keyexpr, key) and self.accepts(key)


@dataclass(frozen=True, slots=True, eq=False)
class LivelinessWatch:
    """One liveliness watch as a link reports to it."""

    keyexpr: str
    channel: Channel[tuple[str, bool]]

    def report(self, key: str, alive: bool) -> None:
        """Pass on a token's change if the token matches this watch."""
        if matches(self.keyexpr, key):
            self.channel.offer((key, alive))


@dataclass(eq=False)
class LocalRoutes:
    """The subscriptions and watches of a link with no router: it matches keys itself.

    Memory hubs share one table among their transports; a serial transport has its own.
    Call on the loop only.
    """

    subscriptions: list[Subscription] = field(default_factory=list)
    watches: list[LivelinessWatch] = field(default_factory=list)

    @contextmanager
    def route(self, subscription: Subscription) -> Iterator[None]:
        """Deliver to `subscription` until the context exits."""
        self.subscriptions.append(subscription)
        try:
            yield
        finally:
            self.subscriptions.remove(subscription)

    @contextmanager
    def watch(self, watch: LivelinessWatch, alive: Iterable[str]) -> Iterator[None]:
        """Report the tokens `alive` now to `watch`, then every change until the context exits."""
        for key in alive:
            watch.report(key, True)
        self.watches.append(watch)
        try:
            yield
        finally:
            self.watches.remove(watch)

    def deliver(self, sample: Sample) -> None:
        """Offer `sample` to every subscription that wants it, in subscription order."""
        for subscription in list(self.subscriptions):  # a consumer may unsubscribe meanwhile
            if subscription.wants(sample.key):
                subscription.channel.offer(sample)

    def matched(self, key: str) -> bool:
        """Does any subscription want `key`?"""
        return any(subscription.wants(key) for subscription in self.subscriptions)

    def notify(self, key: str, alive: bool) -> None:
        """Report a token's change to every watch."""
        for watch in self.watches:
            watch.report(key, alive)


class Transport(abc.ABC):
    """Publish/subscribe over key-expressions.  Use as `async with transport:`.

    A subclass calls `super().__init__()`, routes subscriptions and watches to their
    channels (`_route`, `_route_liveliness`) and calls `_end_channels` when the link
    closes or is lost.
    """

    stats: TransportStats
    chunk_bytes: int = 16 * 1024
    """Default transfer chunk size on this link (`Bus.send_transfer`)."""
    url: str = ""
    """How the link was opened, for log lines."""

    def __init__(self) -> None:
        self.stats = TransportStats()
        self._channels: set[Channel[Sample] | Channel[tuple[str, bool]]] = set()

    @abc.abstractmethod
    async def open(self) -> None:
        """Open the link (session, port).  Raises TransportError."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the link; idempotent."""

    @abc.abstractmethod
    async def publish(self, key: str, payload: bytes) -> None:
        """Send one payload on a concrete key."""

    @asynccontextmanager
    async def subscribe(
        self,
        keyexpr: str,
        *,
        maxsize: int = 1024,
        latest_only: bool = False,
        accept: KeyFilter | None = None,
    ) -> AsyncIterator[AsyncIterator[Sample]]:
        """Receive samples matching `keyexpr` until the context exits.

        Args:
            keyexpr: zenoh key-expression syntax (`*`, `**`).
            maxsize: queue bound.
            latest_only: on overflow drop the oldest (frames, state); otherwise drop the
                newest and count it (commands).
            accept: a further test on the concrete key, applied before the payload is
                copied or queued (one subscription for several codes keeps their order).

        Raises:
            LinkClosed: the link is not open.
        """
        channel: Channel[Sample] = Channel(
            maxsize, latest_only, self.stats, f"{self.url} {keyexpr}"
        )
        async with self._tracked(channel), self._route(Subscription(keyexpr, accept, channel)):
            yield channel

    @asynccontextmanager
    async def watch_liveliness(
        self, keyexpr: str
    ) -> AsyncIterator[AsyncIterator[tuple[str, bool]]]:
        """Yield (token key, alive) whenever a matching token appears or goes.

        Tokens already alive when the watch starts are reported first.

        Raises:
            LinkClosed: the link is not open.
        """
        channel: Channel[tuple[str, bool]] = Channel(
            256, False, self.stats, f"{self.url} alive {keyexpr}"
        )
        async with (
            self._tracked(channel),
            self._route_liveliness(LivelinessWatch(keyexpr, channel)),
        ):
            yield channel

    @asynccontextmanager
    async def _tracked(
        self, channel: Channel[Sample] | Channel[tuple[str, bool]]
    ) -> AsyncIterator[None]:
        """Hold `channel` among those `_end_channels` ends; close it when the context exits."""
        self._channels.add(channel)
        try:
            yield
        finally:
            self._channels.discard(channel)
            channel.close()

    def _end_channels(self) -> None:
        """End every subscription's and watch's iteration (the link closed or was lost)."""
        for channel in self._channels:
            channel.close()

    @abc.abstractmethod
    def _route(self, subscription: Subscription) -> AbstractAsyncContextManager[None]:
        """Deliver the samples `subscription` wants to its channel until the context exits.

        Raises:
            LinkClosed: the link is not open.
        """

    @abc.abstractmethod
    def _route_liveliness(self, watch: LivelinessWatch) -> AbstractAsyncContextManager[None]:
        """Report the matching tokens alive now to `watch`, then their changes, until exit.

        Raises:
            LinkClosed: the link is not open.
        """

    async def matched(self, key: str) -> bool:
        """Does anyone subscribe to `key` right now?  Links that cannot know (serial) say True."""
        return True

    @abc.abstractmethod
    def liveliness_token(self, keyexpr: str) -> AbstractAsyncContextManager[None]:
        """Announce `keyexpr` as alive until the context exits (or the process dies)."""

    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()


async def open_retrying(transport: Transport, timeout_s: float, retry_s: float = 0.25) -> None:
    """Open `transport`, retrying while it fails (router down, no port yet) until `timeout_s`.

    Raises:
        LinkClosed: still failing at the deadline (chained to the last error).
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    attempt = 0
    while True:
        attempt += 1
        try:
            await transport.open()
            return
        except TransportError as err:
            if loop.time() + retry_s > deadline:
                raise LinkClosed(
                    f"{transport.url} (gave up after {attempt} attempts, {timeout_s:g} s)"
                ) from err
            if attempt == 1:
                log.warning("%s: %s; retrying for up to %g s", transport.url, err, timeout_s)
            await asyncio.sleep(retry_s)
