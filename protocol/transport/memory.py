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
from protocol.transport.base import LivelinessWatch, LocalRoutes, Sample, Subscription, Transport

log = logging.getLogger(__name__)


@dataclass(eq=False)
class _Hub:
    """The shared medium of one `memory://NAME`."""

    routes: LocalRoutes = field(default_factory=LocalRoutes)
    tokens: Counter[str] = field(default_factory=Counter)


_HUBS: weakref.WeakValueDictionary[str, _Hub] = weakref.WeakValueDictionary()


class MemoryTransport(Transport):
    """Publish/subscribe inside one process.

    Args:
        name: the hub to join; transports with the same name see each other.
    """

    def __init__(self, name: str = "default") -> None:
        super().__init__()
        hub = _HUBS.get(name)
        if hub is None:
            hub = _Hub()
            _HUBS[name] = hub
        self._hub = hub
        self.name = name
        self.url = f"memory://{name}"
        self._open = False

    async def open(self) -> None:
        """Nothing to connect; marks the transport usable."""
        self._open = True

    async def close(self) -> None:
        """Marks the transport closed and ends its subscriptions' and watches' iterations."""
        self._open = False
        self._end_channels()

    def _check_open(self) -> None:
        if not self._open:
            raise LinkClosed(self.url)

    async def publish(self, key: str, payload: bytes) -> None:
        """Deliver to every matching subscription on the hub, in order."""
        self._check_open()
        self.stats.sent += 1
        self._hub.routes.deliver(Sample(key, bytes(payload)))

    async def matched(self, key: str) -> bool:
        """True if a subscription on the hub matches `key`."""
        return self._hub.routes.matched(key)

    @asynccontextmanager
    async def _route(self, subscription: Subscription) -> AsyncIterator[None]:
        """Join the hub's routes until the context exits."""
        self._check_open()
        with self._hub.routes.route(subscription):
            yield

    @asynccontextmanager
    async def liveliness_token(self, keyexpr: str) -> AsyncIterator[None]:
        """Hold a token on the hub until the context exits."""
        self._check_open()
        self._hub.tokens[keyexpr] += 1
        if self._hub.tokens[keyexpr] == 1:
            self._hub.routes.notify(keyexpr, True)
        try:
            yield
        finally:
            self._hub.tokens[keyexpr] -= 1
            if self._hub.tokens[keyexpr] == 0:
                del self._hub.tokens[keyexpr]
                self._hub.routes.notify(keyexpr, False)

    @asynccontextmanager
    async def _route_liveliness(self, watch: LivelinessWatch) -> AsyncIterator[None]:
        """Report the hub's tokens: those alive now first, then changes."""
        self._check_open()
        with self._hub.routes.watch(watch, self._hub.tokens):
            yield
