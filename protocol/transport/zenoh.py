"""The zenoh transport: asyncio over zenoh-python (which has no asyncio API).

Zenoh calls our callbacks on its own threads.  They never block and never call
zenoh: they copy the payload and hop to the loop with `call_soon_threadsafe`
into a bounded `Channel` (drop policy counted in `stats`); that keeps order
(docs/ARCHITECTURE.md §7).  Sessions are closed in `close()` — an unclosed session hangs the
interpreter.

A session listens narrowly unless told otherwise: peers on `tcp/127.0.0.1:0`, routers
on `tcp/127.0.0.1:7447` (zenoh's own defaults are every interface), and multicast
scouting is off unless `scout=True` (zenoh's default is on).  Credentials, when given,
go in `transport/auth/usrpwd`; the router checks them (`protocol.acl`).

Sends never block the event loop (the servo loop runs on it).  How a put behaves
under back-pressure depends on what it carries (`send_policy`):

* telemetry and real-time traffic — FRAME, STATE, MOTOR-CURRENTS, G64-REQUEST,
  G64-REPLY — use CongestionControl.DROP and are put from the loop thread, where a
  dropping put returns at once: a late camera frame or bus cycle is worth less than
  none (a lost G64 cycle is a missed cycle to the controller; a stale one would apply
  old drive);  G64 cycles also go at REAL_TIME priority, ahead of bulk transfers;
* commands and transfers use CongestionControl.BLOCK, so they are not lost under
  back-pressure, and are put from one sender thread (which keeps their order) with a
  deadline (`command_timeout_s`): past it the send fails with LinkTimeout instead of
  stalling every task of the daemon.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass
from typing import Protocol, cast

import zenoh

from protocol.codes import Code
from protocol.credentials import Credentials
from protocol.errors import LinkClosed, LinkTimeout, TransportError
from protocol.transport.base import LivelinessWatch, Sample, Subscription, Transport

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")

DEFAULT_LISTEN: dict[str, tuple[str, ...]] = {
    "peer": ("tcp/127.0.0.1:0",),
    "router": ("tcp/127.0.0.1:7447",),
    "client": (),
}
"""Where a session listens when no endpoint is given: loopback only (clients never listen)."""

COMMAND_TIMEOUT_S = 2.0
"""Deadline of a blocking (command) put under back-pressure."""

DROPPABLE: frozenset[Code] = frozenset(
    {Code.FRAME, Code.STATE, Code.MOTOR_CURRENTS, Code.G64_REQUEST, Code.G64_REPLY}
)
"""Messages better lost than late: put with CongestionControl.DROP."""


class _Undeclarable(Protocol):
    """A zenoh subscriber or liveliness token (the stubs leave `undeclare` untyped)."""

    def undeclare(self) -> None: ...


@dataclass(frozen=True, slots=True)
class SendPolicy:
    """How the puts on one key behave under back-pressure."""

    droppable: bool
    priority: zenoh.Priority


def send_policy(key: str) -> SendPolicy:
    """The policy for a `workcell/<cell>/<from>/<to>/<message>` key (others: a command)."""
    try:
        code = Code(key.rsplit("/", 1)[-1])
    except ValueError:
        return SendPolicy(False, zenoh.Priority.DEFAULT)
    if code in (Code.G64_REQUEST, Code.G64_REPLY):
        return SendPolicy(True, zenoh.Priority.REAL_TIME)
    return SendPolicy(code in DROPPABLE, zenoh.Priority.DEFAULT)


class ZenohTransport(Transport):
    """One zenoh session.

    Args:
        mode: "peer", "client" or "router" (a router-mode session *is* a router).
        connect: endpoints to connect to, e.g. "tcp/127.0.0.1:7447".
        listen: endpoints to listen on.
        lease_s: link lease: how soon a hung peer's liveliness token expires (zenoh default 10 s).
        credentials: this session's user/password for a router with access control.
        scout: multicast scouting on the LAN (off: sessions meet only by explicit endpoints).
        options: further zenoh config as {json5 path: value},
            e.g. {"access_control": {...}} for a router.
        command_timeout_s: deadline of a blocking (command) put under back-pressure.
    """

    def __init__(
        self,
        mode: str = "peer",
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        *,
        lease_s: float | None = None,
        credentials: Credentials | None = None,
        scout: bool = False,
        options: Mapping[str, object] | None = None,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, got {mode!r}")
        if mode == "client" and not connect:
            raise ValueError("a zenoh client needs at least one --connect endpoint")
        super().__init__()
        self.mode = mode
        self.connect = tuple(connect)
        self.listen = tuple(listen) or DEFAULT_LISTEN[mode]
        self.lease_s = lease_s
        self.credentials = credentials
        self.scout = scout
        self.options = dict(options or {})
        self.command_timeout_s = command_timeout_s
        query = "&".join(
            [
                f"mode={mode}",
                *(f"connect={e}" for e in self.connect),
                *(f"listen={e}" for e in self.listen),
            ]
        )
        self.url = f"zenoh:?{query}"
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, tuple[zenoh.Publisher, SendPolicy]] = {}
        self._sender: ThreadPoolExecutor | None = None

    def config(self) -> zenoh.Config:
        """The zenoh config for this transport (a fresh object: zenoh.open consumes it)."""
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.scout))
        if self.credentials is not None:
            usrpwd = {"user": self.credentials.user, "password": self.credentials.password}
            conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if self.lease_s is not None:
            conf.insert_json5("transport/link/tx/lease", json.dumps(int(self.lease_s * 1000)))
        for path, value in self.options.items():
            conf.insert_json5(path, json.dumps(value))
        return conf

    @property
    def session(self) -> zenoh.Session:
        """The open session; LinkClosed if there is none."""
        if self._session is None:
            raise LinkClosed(self.url)
        return self._session

    async def open(self) -> None:
        """One attempt to open the session (see `open_retrying` for a deadline)."""
        if self._session is not None:
            return
        try:
            self._session = await asyncio.to_thread(zenoh.open, self.config())
        except zenoh.ZError as err:
            who = f" as {self.credentials.user}" if self.credentials else " without credentials"
            raise TransportError(f"{self.url}: cannot open zenoh session{who}: {err}") from err
        log.info("zenoh session %s open (%s)", self._session.zid(), self.url)

    async def close(self) -> None:
        """Undeclare publishers and close the session; idempotent."""
        session, self._session = self._session, None
        if session is None:
            return
        sender, self._sender = self._sender, None
        if sender is not None:  # let queued commands go out (each bounded by zenoh itself)
            await asyncio.to_thread(sender.shutdown, wait=True)
        publishers, self._publishers = self._publishers, {}
        for publisher, _ in publishers.values():
            publisher.undeclare()  # type: ignore[no-untyped-call]
        await asyncio.to_thread(session.close)
        self._end_channels()  # every iteration still waiting on this session
        log.info("zenoh session closed (%s)", self.url)

    def _publisher(self, key: str) -> tuple[zenoh.Publisher, SendPolicy]:
        """The key's publisher, declared once (on the loop thread) with the key's policy."""
        entry = self._publishers.get(key)
        if entry is None:
            policy = send_policy(key)
            congestion = (
                zenoh.CongestionControl.DROP if policy.droppable else zenoh.CongestionControl.BLOCK
            )
            publisher = self.session.declare_publisher(
                key,
                congestion_control=congestion,
                priority=policy.priority,
                express=policy.priority == zenoh.Priority.REAL_TIME,
            )
            entry = self._publishers[key] = (publisher, policy)
        return entry

    async def publish(self, key: str, payload: bytes) -> None:
        """Put one payload without blocking the loop (see the module docstring).

        Raises:
            LinkTimeout: a command could not be queued within `command_timeout_s`.
            TransportError: zenoh refused the put.
        """
        publisher, policy = self._publisher(key)
        try:
            if policy.droppable:
                publisher.put(payload)
            else:
                if self._sender is None:
                    self._sender = ThreadPoolExecutor(1, thread_name_prefix="zenoh-send")
                put = asyncio.wrap_future(self._sender.submit(publisher.put, payload))
                async with asyncio.timeout(self.command_timeout_s):
                    await asyncio.shield(put)
        except TimeoutError:
            raise LinkTimeout(f"{self.url}: put on {key}", self.command_timeout_s) from None
        except zenoh.ZError as err:
            raise TransportError(f"{self.url}: put on {key} failed: {err}") from err
        self.stats.sent += 1

    async def matched(self, key: str) -> bool:
        """True once a subscriber matching `key` is known to this session (routes propagated)."""
        # The stubs say bool; the object is a MatchingStatus, always truthy (STYLE.md).
        status = cast(zenoh.MatchingStatus, self._publisher(key)[0].matching_status)
        return bool(status.matching)

    @asynccontextmanager
    async def _route(self, subscription: Subscription) -> AsyncIterator[None]:
        """A zenoh subscriber feeding `subscription`'s channel until the context exits."""
        loop = asyncio.get_running_loop()
        channel = subscription.channel

        def on_sample(
            sample: zenoh.Sample,
        ) -> None:  # zenoh thread: filter, copy and hop, nothing else
            key = str(sample.key_expr)
            if subscription.accepts(key):
                channel.offer_threadsafe(loop, Sample(key, sample.payload.to_bytes()))

        def on_drop() -> None:  # zenoh thread: the subscriber is gone
            channel.close_threadsafe(loop)

        with self._held(
            self.session.declare_subscriber(
                subscription.keyexpr, zenoh.handlers.Callback(on_sample, on_drop)
            )
        ):
            yield

    @asynccontextmanager
    async def liveliness_token(self, keyexpr: str) -> AsyncIterator[None]:
        """A zenoh liveliness token: peers see it go on close, crash or lease expiry."""
        with self._held(self.session.liveliness().declare_token(keyexpr)):
            yield

    @asynccontextmanager
    async def _route_liveliness(self, watch: LivelinessWatch) -> AsyncIterator[None]:
        """A liveliness subscriber; history=True reports the tokens already alive."""
        loop = asyncio.get_running_loop()
        channel = watch.channel

        def on_change(sample: zenoh.Sample) -> None:  # zenoh thread
            channel.offer_threadsafe(
                loop, (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            )

        with self._held(
            self.session.liveliness().declare_subscriber(
                watch.keyexpr, zenoh.handlers.Callback(on_change), history=True
            )
        ):
            yield

    @contextmanager
    def _held(self, declared: _Undeclarable) -> Iterator[None]:
        """Keep a subscriber or token declared until the context exits.

        Closing the session undeclares everything on it, so after `close` there is
        nothing left to undeclare (and zenoh would refuse).
        """
        try:
            yield
        finally:
            if self._session is not None:
                declared.undeclare()
