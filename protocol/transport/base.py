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
"""

from __future__ import annotations

import abc
import asyncio
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

from protocol.errors import LinkClosed, TransportError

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


class Transport(abc.ABC):
    """Publish/subscribe over key-expressions.  Use as `async with transport:`."""

    stats: TransportStats
    chunk_bytes: int = 16 * 1024
    """Default transfer chunk size on this link (`Bus.send_transfer`)."""
    url: str = ""
    """How the link was opened, for log lines."""

    @abc.abstractmethod
    async def open(self) -> None:
        """Open the link (session, port).  Raises TransportError."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the link; idempotent."""

    @abc.abstractmethod
    async def publish(self, key: str, payload: bytes) -> None:
        """Send one payload on a concrete key."""

    @abc.abstractmethod
    def subscribe(
        self,
        keyexpr: str,
        *,
        maxsize: int = 1024,
        latest_only: bool = False,
        accept: KeyFilter | None = None,
    ) -> AbstractAsyncContextManager[AsyncIterator[Sample]]:
        """Receive samples matching `keyexpr` until the context exits.

        Args:
            keyexpr: zenoh key-expression syntax (`*`, `**`).
            maxsize: queue bound.
            latest_only: on overflow drop the oldest (frames, state); otherwise drop the
                newest and count it (commands).
            accept: a further test on the concrete key, applied before the payload is
                copied or queued (one subscription for several codes keeps their order).
        """

    async def matched(self, key: str) -> bool:
        """Does anyone subscribe to `key` right now?  Links that cannot know (serial) say True."""
        return True

    @abc.abstractmethod
    def liveliness_token(self, keyexpr: str) -> AbstractAsyncContextManager[None]:
        """Announce `keyexpr` as alive until the context exits (or the process dies)."""

    @abc.abstractmethod
    def watch_liveliness(
        self, keyexpr: str
    ) -> AbstractAsyncContextManager[AsyncIterator[tuple[str, bool]]]:
        """Yield (token key, alive) whenever a matching token appears or goes.

        Tokens already alive when the watch starts are reported first.
        """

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
