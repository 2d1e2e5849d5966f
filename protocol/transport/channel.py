"""Bounded hand-over queues between producers (zenoh threads, serial readers) and the loop.

Every subscription of every transport ends in a `Channel`.  It never blocks the
producer: on overflow it drops the oldest item (`latest_only`, for frames and
state) or the newest one (commands, so the order of what was kept is the order
sent) and counts the drop in the owner's `TransportStats`.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING, Generic, TypeVar

if TYPE_CHECKING:  # base imports this module: it builds every subscription's channel
    from protocol.transport.base import TransportStats

log = logging.getLogger(__name__)

T = TypeVar("T")
_END = object()


class Channel(Generic[T], AsyncIterator[T]):
    """A bounded queue with a counted drop policy; iterate it with `async for`.

    Args:
        maxsize: queue bound (≥ 1).
        latest_only: on overflow drop the oldest item instead of the new one.
        stats: counters to charge `received` and `dropped` to.
        name: what the channel carries, for log lines.
    """

    def __init__(self, maxsize: int, latest_only: bool, stats: TransportStats, name: str) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._queue: asyncio.Queue[object] = asyncio.Queue(
            maxsize + 1
        )  # +1: room for the end marker
        self._maxsize = maxsize
        self._latest_only = latest_only
        self._stats = stats
        self._name = name
        self._closed = False

    def offer(self, item: T) -> None:
        """Queue `item` (call on the loop); never blocks, drops by policy when full."""
        if self._closed:
            return
        self._stats.received += 1
        if self._queue.qsize() >= self._maxsize:
            self._stats.dropped += 1
            dropped = self._stats.dropped
            if dropped & (dropped - 1) == 0:  # 1, 2, 4, 8 ...: visible but never a flood
                log.warning(
                    "%s: queue full (%d), %d dropped so far", self._name, self._maxsize, dropped
                )
            if not self._latest_only:
                return
            self._queue.get_nowait()
        self._queue.put_nowait(item)

    def offer_threadsafe(self, loop: asyncio.AbstractEventLoop, item: T) -> None:
        """Hop from a foreign thread to the loop and offer there; ignores a closed loop."""
        try:
            loop.call_soon_threadsafe(self.offer, item)
        except RuntimeError:  # loop closed while the producer thread was still delivering
            pass

    def close(self) -> None:
        """End the iteration after the items already queued (call on the loop)."""
        if not self._closed:
            self._closed = True
            self._queue.put_nowait(_END)

    def close_threadsafe(self, loop: asyncio.AbstractEventLoop) -> None:
        """`close` from a foreign thread."""
        try:
            loop.call_soon_threadsafe(self.close)
        except RuntimeError:
            pass

    def qsize(self) -> int:
        """Items waiting."""
        return self._queue.qsize()

    def __aiter__(self) -> Channel[T]:
        return self

    async def __anext__(self) -> T:
        item = await self._queue.get()
        if item is _END:
            self._queue.put_nowait(_END)  # later readers end too
            raise StopAsyncIteration
        return item  # type: ignore[return-value]
