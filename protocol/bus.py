"""The Bus: one party's view of the cell, typed messages on `workcell/<cell>/<from>/<to>/<msg>`.

A Bus wraps a default transport plus optional per-peer links
(`links={"planner": serial_transport}`): messages to a peer with a link go over
that link, everything else over the default transport; subscriptions listen on
all of them, so any inter-daemon link can be a serial cable (issue 8).
Undecodable input is logged, counted in `bus.stats` and skipped; it never ends a
subscription.  What decodes but still makes a handler raise is caught by `bus.guard`
(a `MessageGuard`), one line at each daemon's inbox loop:

    async for env in inbox:
        with bus.guard(env):
            handle(env.message)

so no single message can stop a daemon.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Mapping
from contextlib import AsyncExitStack, asynccontextmanager
from dataclasses import dataclass
from types import TracebackType

from protocol.codec import decode, encode
from protocol.codes import PARTIES, Code
from protocol.errors import DecodeError, LinkTimeout
from protocol.keys import ANY, DEFAULT_CELL, Key, alive, key, parse
from protocol.messages import Message
from protocol.transfer import TransferSender
from protocol.transport.base import Sample, Transport, TransportStats
from protocol.transport.channel import Channel

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Envelope:
    """A received message and the key it came on (who sent it, to whom)."""

    key: Key
    message: Message


class MessageGuard:
    """Keeps one message's handler exception from ending the loop that handles messages.

    `with guard(envelope):` around the handling of one message: an exception there (any
    `Exception`; cancellation and `KeyboardInterrupt` pass) is counted under its kind — the
    message's key and the exception's type — in `failures` and in `stats` ("handler-error"),
    and logged rate-limited: the first of a kind at ERROR with its traceback, later ones one
    line at counts 2, 4, 8 … (as queue drops are).  Then the loop goes on with the next
    message.  Handlers stay responsible for what they half-applied; the guard is the net
    under them, not a licence to raise.

    Args:
        owner: who handles (a party name), for log lines.
        stats: counters to charge; default a fresh `TransportStats`.
    """

    def __init__(self, owner: str, stats: TransportStats | None = None) -> None:
        self.owner = owner
        self.stats = stats if stats is not None else TransportStats()
        self.failures: dict[str, int] = {}

    def __call__(self, what: Envelope | Key) -> _Handling:
        """A context manager for handling the message of `what` (an envelope or its key)."""
        k = what.key if isinstance(what, Envelope) else what
        return _Handling(self, f"{k.sender}>{k.recipient}:{k.code.value}")

    def failed(self, where: str, err: BaseException) -> None:
        """Count and (rate-limited) log one failure of handling `where`."""
        kind = f"{where} {type(err).__name__}"
        count = self.failures[kind] = self.failures.get(kind, 0) + 1
        self.stats.reject("handler-error")
        if count == 1:
            log.error("%s: handling %s failed; going on", self.owner, where, exc_info=err)
        elif count & (count - 1) == 0:  # 2, 4, 8 ...: visible but never a flood
            log.error("%s: handling %s failed %d times: %s", self.owner, where, count, err)


class _Handling:
    """One message under a `MessageGuard`: swallows (after counting) what its body raises."""

    __slots__ = ("_guard", "_where")

    def __init__(self, guard: MessageGuard, where: str) -> None:
        self._guard = guard
        self._where = where

    def __enter__(self) -> None:
        return None

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool:
        if exc is None or not isinstance(exc, Exception):
            return False  # nothing raised, or cancellation: let it through
        self._guard.failed(self._where, exc)
        return True


class Bus:
    """Send and receive protocol messages as one party of one cell.

    Args:
        transport: the default link (opened and closed by the caller).
        cell: the cell name, the second chunk of every key.
        party: who this end is (one of `protocol.codes.PARTIES`).
        links: per-peer transports that override the default for sends to that peer.
    """

    def __init__(
        self,
        transport: Transport,
        *,
        cell: str = DEFAULT_CELL,
        party: str,
        links: Mapping[str, Transport] | None = None,
    ) -> None:
        links = dict(links or {})
        for who in (party, *links):
            if who not in PARTIES:
                raise ValueError(f"unknown party {who!r}; parties are {', '.join(PARTIES)}")
        key(cell, party, party, Code.STATE)  # validates the cell name
        self.transport = transport
        self.cell = cell
        self.party = party
        self.links: dict[str, Transport] = links
        self.stats = TransportStats()
        self.guard = MessageGuard(party, self.stats)
        """Wrap each message's handling in `with bus.guard(envelope):` (see `MessageGuard`)."""
        self._transfers = TransferSender()
        self._subscriptions = 0  # active `subscribe` contexts, for `announce_when_subscribed`
        self._subscribed = asyncio.Event()

    def _transports(self) -> list[Transport]:
        unique: dict[int, Transport] = {id(self.transport): self.transport}
        unique.update((id(t), t) for t in self.links.values())
        return list(unique.values())

    def link(self, recipient: str) -> Transport:
        """The transport that reaches `recipient`."""
        return self.links.get(recipient, self.transport)

    async def send(self, recipient: str, msg: Message) -> None:
        """Publish `msg` to `recipient` on its link."""
        k = key(self.cell, self.party, recipient, msg.code)
        await self.link(recipient).publish(k, encode(msg))
        self.stats.sent += 1
        log.debug("sent %s", k)

    async def wait_matched(
        self, recipient: str, code: Code, timeout_s: float, poll_s: float = 0.01
    ) -> None:
        """Wait until `recipient` subscribes to `code` from us (zenoh routes take a few ms).

        Raises:
            LinkTimeout: nobody subscribed within `timeout_s`.
        """
        k = key(self.cell, self.party, recipient, code)
        try:
            async with asyncio.timeout(timeout_s):
                while not await self.link(recipient).matched(k):  # noqa: ASYNC110 - polled status
                    await asyncio.sleep(poll_s)
        except TimeoutError:
            raise LinkTimeout(f"subscriber for {k}", timeout_s) from None

    async def send_transfer(
        self, recipient: str, content: str, body: bytes, *, chunk_bytes: int | None = None
    ) -> int:
        """Send `body` as one transfer (SOF, chunks, EOF); returns the transfer id.

        Args:
            chunk_bytes: data per chunk; default: the link's `chunk_bytes` (smaller on serial).
        """
        link = self.link(recipient)
        msgs = self._transfers.messages(content, body, chunk_bytes or link.chunk_bytes)
        for msg in msgs:
            await self.send(recipient, msg)
        transfer_id: int = msgs[0].transfer_id  # type: ignore[attr-defined]
        return transfer_id

    def _accept(self, sample: Sample) -> Envelope | None:
        try:
            k = parse(sample.key)
            return Envelope(k, decode(sample.payload, expected=k.code))
        except DecodeError as err:
            self.stats.reject("undecodable")
            log.warning("%s: rejected %s: %s", self.party, sample.key, err)
            return None

    async def _forward(
        self, source: AsyncIterator[Sample], out: Channel[Envelope], done: list[int]
    ) -> None:
        try:
            async for sample in source:
                envelope = self._accept(sample)
                if envelope is not None:
                    out.offer(envelope)
        finally:
            done[0] -= 1
            if done[0] == 0:  # every link ended: end the subscriber's iteration too
                out.close()

    @asynccontextmanager
    async def subscribe(
        self,
        *codes: Code,
        sender: str = ANY,
        recipient: str | None = None,
        maxsize: int = 256,
        latest_only: bool = False,
    ) -> AsyncIterator[AsyncIterator[Envelope]]:
        """Receive `codes` (all, if none) from `sender` to `recipient` (default: this party).

        Yields an async iterator of `Envelope`s; it ends only if every link closes.
        """
        to = self.party if recipient is None else recipient
        # One subscription per link for all the codes, so their order is kept (SOF, chunks, EOF).
        keyexpr = key(self.cell, sender, to, codes[0] if len(codes) == 1 else ANY)
        names = frozenset(c.value for c in codes)
        accept = None if len(codes) < 2 else (lambda k: k.rpartition("/")[2] in names)
        out: Channel[Envelope] = Channel(
            maxsize, latest_only, self.stats, f"{self.party} {keyexpr}"
        )
        async with AsyncExitStack() as stack:
            sources = [
                (
                    t,
                    await stack.enter_async_context(
                        t.subscribe(
                            keyexpr, maxsize=maxsize, latest_only=latest_only, accept=accept
                        )
                    ),
                )
                for t in self._transports()
            ]
            done = [len(sources)]
            tasks = [
                asyncio.create_task(
                    self._forward(src, out, done), name=f"bus.{self.party}.recv[{t.url}]"
                )
                for t, src in sources
            ]
            self._subscriptions += 1
            self._subscribed.set()
            try:
                yield out
            finally:
                self._subscriptions -= 1
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)

    @asynccontextmanager
    async def announce(self) -> AsyncIterator[None]:
        """Hold this party's liveliness token on every link until the context exits."""
        async with AsyncExitStack() as stack:
            for t in self._transports():
                await stack.enter_async_context(t.liveliness_token(alive(self.cell, self.party)))
            yield

    async def announce_when_subscribed(self, count: int, timeout_s: float = 10.0) -> None:
        """Hold the liveliness token (as `announce`) once `count` subscriptions are active,
        until cancelled: a party is seen UP only when it can hear what it is sent (a token
        declared first lets a message sent at once to the new party be lost).  A daemon runs
        this as one task of its TaskGroup, beside the loops that subscribe.  If they are not
        all subscribed within `timeout_s` it announces anyway, with a warning."""
        try:
            async with asyncio.timeout(timeout_s):
                while self._subscriptions < count:
                    self._subscribed.clear()
                    await self._subscribed.wait()
        except TimeoutError:
            log.warning(
                "%s: %d of %d subscriptions after %.0f s; announcing anyway",
                self.party,
                self._subscriptions,
                count,
                timeout_s,
            )
        async with self.announce():
            await asyncio.Future()  # until cancelled

    @asynccontextmanager
    async def watch_alive(self, party: str) -> AsyncIterator[AsyncIterator[bool]]:
        """Yield True when `party` is (or comes) alive, False when it goes (on its link)."""
        async with self.link(party).watch_liveliness(alive(self.cell, party)) as changes:

            async def states() -> AsyncIterator[bool]:
                async for _, is_alive in changes:
                    yield is_alive

            yield states()
