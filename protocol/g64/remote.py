"""The G64 register map over any transport: G64-REQUEST / G64-REPLY (also the serial bridge's).

One request is one bus cycle: `writes` (address, byte) pairs applied atomically,
then `reads` read from one instant; the reply echoes `req_id` and carries the
bytes read in request order, or `error` (then nothing was written).  The client
matches replies by `req_id`, so several cycles may be in flight; a reply that
does not arrive within `timeout_s` is retried `retries` times (a cycle is
idempotent: DAC writes and reads), then LinkTimeout.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
from collections.abc import AsyncIterator, Mapping, Sequence
from contextlib import AsyncExitStack

from protocol.bus import Bus, Envelope
from protocol.codec import check
from protocol.codes import Code
from protocol.errors import DecodeError, LinkTimeout, RegisterError
from protocol.g64.registers import RegisterMap
from protocol.keys import DEFAULT_CELL
from protocol.messages import G64Reply, G64Request
from protocol.transport.base import Transport, open_retrying

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 0.25


class RemoteRegisterMap(RegisterMap):
    """A RegisterMap client: each bus cycle is one request/reply trip to `server_party`.

    Args:
        bus_or_transport: a Bus (its party is the client), or a transport to build one on.
        cell: the cell (used when a transport is given).
        server_party: who serves the map ("sim" for the simulator, "bridge" for hardware).
        timeout_s: deadline for each reply.
        party: the client's party when a transport is given.
        retries: how many times a timed-out cycle is re-sent.
        owns_transport: open (retrying until `open_timeout_s`) and close the transport
            (`open_register_map` sets it).
        open_timeout_s: how long an owned transport keeps retrying to open.
    """

    def __init__(
        self,
        bus_or_transport: Bus | Transport,
        cell: str = DEFAULT_CELL,
        server_party: str = "sim",
        timeout_s: float = DEFAULT_TIMEOUT_S,
        *,
        party: str = "controller",
        retries: int = 2,
        owns_transport: bool = False,
        open_timeout_s: float = 30.0,
    ) -> None:
        if isinstance(bus_or_transport, Bus):
            self.bus = bus_or_transport
        else:
            self.bus = Bus(bus_or_transport, cell=cell, party=party)
        self.server_party = server_party
        self.timeout_s = timeout_s
        self.retries = retries
        self._owns_transport = owns_transport
        self.open_timeout_s = open_timeout_s
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future[G64Reply]] = {}
        self._stack: AsyncExitStack | None = None
        self._started = asyncio.Lock()
        self.timeouts = 0

    async def open(self) -> None:
        """Open an owned transport, start listening for replies (idempotent; done on first use)."""
        async with self._started:
            if self._stack is not None:
                return
            stack = AsyncExitStack()
            if self._owns_transport:
                await open_retrying(self.bus.transport, self.open_timeout_s)
                stack.push_async_callback(self.bus.transport.close)
            replies = await stack.enter_async_context(
                self.bus.subscribe(Code.G64_REPLY, sender=self.server_party, maxsize=1024)
            )
            task = asyncio.create_task(self._receive(replies), name=f"g64.{self.bus.party}.replies")

            async def stop() -> None:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

            stack.push_async_callback(stop)
            self._stack = stack

    async def _receive(self, replies: AsyncIterator[Envelope]) -> None:
        async for envelope in replies:
            with self.bus.guard(envelope):
                reply = envelope.message
                if not isinstance(reply, G64Reply):
                    continue
                future = self._waiting.get(reply.req_id)
                if future is None or future.done():
                    log.debug("late or unknown G64 reply %d", reply.req_id)
                    continue
                future.set_result(reply)

    async def close(self) -> None:
        """Stop listening (and close an owned transport); pending cycles fail with LinkTimeout."""
        stack, self._stack = self._stack, None
        if stack is not None:
            await stack.aclose()

    async def exchange(self, values: Mapping[int, int], addresses: Sequence[int]) -> bytes:
        """One bus cycle in one trip; RegisterError if refused, LinkTimeout if nobody answers."""
        await self.open()
        writes = tuple((int(a), int(v)) for a, v in values.items())
        reads = tuple(int(a) for a in addresses)
        try:  # what the server's decoder would refuse (a byte over 255 …) fails here, at once
            check(G64Request(0, writes, reads))
        except DecodeError as err:
            raise RegisterError(str(err)) from None
        loop = asyncio.get_running_loop()
        for attempt in range(self.retries + 1):
            req_id = next(self._ids)
            future: asyncio.Future[G64Reply] = loop.create_future()
            self._waiting[req_id] = future
            try:
                await self.bus.send(self.server_party, G64Request(req_id, writes, reads))
                async with asyncio.timeout(self.timeout_s):
                    reply = await future
            except TimeoutError:
                self.timeouts += 1
                log.warning(
                    "G64 cycle %d: no reply from %s (attempt %d)",
                    req_id,
                    self.server_party,
                    attempt + 1,
                )
                continue
            finally:
                del self._waiting[req_id]
            if reply.error:
                raise RegisterError(f"{self.server_party}: {reply.error}")
            if len(reply.data) != len(reads):
                raise RegisterError(
                    f"{self.server_party}: {len(reply.data)} bytes for {len(reads)} reads"
                )
            return reply.data
        raise LinkTimeout(f"G64 cycle to {self.server_party}", self.timeout_s * (self.retries + 1))

    async def read(self, addresses: Sequence[int]) -> bytes:
        """Read byte registers (one trip)."""
        return await self.exchange({}, addresses)

    async def write(self, values: Mapping[int, int]) -> None:
        """Write byte registers (one trip)."""
        await self.exchange(values, ())


async def serve_register_map(bus: Bus, regmap: RegisterMap, *, sender: str = "*") -> None:
    """Answer G64-REQUESTs addressed to `bus.party` from `regmap`, until cancelled.

    A refused cycle (bad address or value) is answered with `error`, logged and
    counted in `bus.stats`; the server keeps running.
    """
    async with bus.subscribe(Code.G64_REQUEST, sender=sender, maxsize=1024) as requests:
        async for envelope in requests:
            with bus.guard(envelope):
                request = envelope.message
                if not isinstance(request, G64Request):
                    continue
                try:
                    data = await regmap.exchange(dict(request.writes), request.reads)
                    reply = G64Reply(request.req_id, data=data)
                except RegisterError as err:
                    bus.stats.reject("register")
                    log.warning(
                        "G64 request %d from %s refused: %s",
                        request.req_id,
                        envelope.key.sender,
                        err,
                    )
                    reply = G64Reply(request.req_id, error=str(err))
                await bus.send(envelope.key.sender, reply)
