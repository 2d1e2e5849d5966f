"""An in-process transport: named hubs that deliver to every matching subscription.

A real implementation of the interface (like httpx's MockTransport), not a mock:
bounded queues, drop policy, key matching and liveliness behave as on the wire,
so unit tests of the daemons exercise the same code paths.  `memory://NAME`
joins the hub NAME; transports on the same hub see each other.
"""

from __future__ import annotations

import logging
import weakref
from collections import Counter
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from protocol.errors import LinkClosed
from protocol.transport.base import KeyFilter, Sample, Transport, TransportStats
from protocol.transport.channel import Channel
from protocol.transport.keyexpr import matches

log = logging.getLogger(__name__)


@dataclass(eq=False)
class _Hub:
    """The shared medium of one `memory://NAME`."""

    subscribers: list[tuple[str, Channel[Sample], KeyFilter | None]] = field(default_factory=list)
    tokens: Counter[str] = field(default_factory=Counter)
    watchers: list[tuple[str, Channel[tuple[str, bool]]]] = field(default_factory=list)

    def notify(self, key: str, alive: bool) -> None:
        for pattern, channel in self.watchers:
            if matches(pattern, key):
                channel.offer((key, alive))


_HUBS: weakref.WeakValueDictionary[str, _Hub] = weakref.WeakValueDictionary()


class MemoryTransport(Transport):
    """Publish/subscribe inside one process.

    Args:
        name: the hub to join; transports with the same name see each other.
    """

    def __init__(self, name: str = "default") -> None:
        hub = _HUBS.get(name)
        if hub is None:
            hub = _Hub()
            _HUBS[name] = hub
        self._hub = hub
        self.name = name
        self.url = f"memory://{name}"
        self.stats = TransportStats()
        self._open = False
        self._channels: set[Channel[Sample]] = set()

    async def open(self) -> None:
        """Nothing to connect; marks the transport usable."""
        self._open = True

    async def close(self) -> None:
        """Marks the transport closed and ends its subscriptions' iterations."""
        self._open = False
        for channel in self._channels:
            channel.close()

    def _check_open(self) -> None:
        if not self._open:
            raise LinkClosed(self.url)

    async def publish(self, key: str, payload: bytes) -> None:
        """Deliver to every matching subscription on the hub, in order."""
        self._check_open()
        sample = Sample(key, bytes(payload))
        self.stats.sent += 1
        for pattern, channel, accept in list(self._hub.subscribers):
            if matches(pattern, key) and (accept is None or accept(key)):
                channel.offer(sample)

    async def matched(self, key: str) -> bool:
        """True if a subscription on the hub matches `key`."""
        return any(matches(p, key) and (a is None or a(key)) for p, _, a in self._hub.subscribers)

    @asynccontextmanager
    async def subscribe(
        self,
        keyexpr: str,
        *,
        maxsize: int = 1024,
        latest_only: bool = False,
        accept: KeyFilter | None = None,
    ) -> AsyncIterator[AsyncIterator[Sample]]:
        """Receive samples matching `keyexpr` until the context exits."""
        self._check_open()
        channel: Channel[Sample] = Channel(
            maxsize, latest_only, self.stats, f"{self.url} {keyexpr}"
        )
        entry = (keyexpr, channel, accept)
        self._hub.subscribers.append(entry)
        self._channels.add(channel)
        try:
            yield channel
        finally:
            self._hub.subscribers.remove(entry)
            self._channels.discard(channel)
            channel.close()

    @asynccontextmanager
    async def liveliness_token(self, keyexpr: str) -> AsyncIterator[None]:
        """Hold a token on the hub until the context exits."""
        self._check_open()
        self._hub.tokens[keyexpr] += 1
        if self._hub.tokens[keyexpr] == 1:
            self._hub.notify(keyexpr, True)
        try:
            yield
        finally:
            self._hub.tokens[keyexpr] -= 1
            if self._hub.tokens[keyexpr] == 0:
                del self._hub.tokens[keyexpr]
                self._hub.notify(keyexpr, False)

    @asynccontextmanager
    async def watch_liveliness(
        self, keyexpr: str
    ) -> AsyncIterator[AsyncIterator[tuple[str, bool]]]:
        """Report tokens matching `keyexpr`: those alive now first, then changes."""
        self._check_open()
        channel: Channel[tuple[str, bool]] = Channel(
            256, False, self.stats, f"{self.url} alive {keyexpr}"
        )
        for key in self._hub.tokens:
            if matches(keyexpr, key):
                channel.offer((key, True))
        entry = (keyexpr, channel)
        self._hub.watchers.append(entry)
        try:
            yield channel
        finally:
            self._hub.watchers.remove(entry)
            channel.close()
