"""Daemon plumbing every service shares: logging, signals, bus arguments, opening the bus.

async def run(cfg):
    async with open_bus(cfg, "planner") as bus, bus.announce():
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="planner.signals")
                ...
        except* Shutdown:
            log.info("planner stopped")
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
from collections.abc import AsyncIterator, Mapping, Sequence
from contextlib import AsyncExitStack, asynccontextmanager
from typing import Any, NoReturn

import zenoh

from protocol.bus import Bus
from protocol.keys import DEFAULT_CELL
from protocol.transport import open_transport
from protocol.transport.base import Transport, open_retrying
from protocol.transport.zenoh import ZenohTransport

log = logging.getLogger(__name__)

DEFAULT_OPEN_TIMEOUT_S = 30.0
DEFAULT_LEASE_S = 3.0
"""Daemons use a short zenoh lease so a hung peer's liveliness token goes within seconds."""


def configure_logging(verbosity: int = 0) -> None:
    """Root logging for a daemon's `__main__`: -1 WARNING, 0 INFO, ≥1 DEBUG; zenoh's at error."""
    level = logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", force=True
    )
    zenoh.init_log_from_env_or("error")


class Shutdown(Exception):
    """Raised inside the daemon's TaskGroup to stop it cleanly (SIGINT/SIGTERM)."""

    def __init__(self, signum: int = 0) -> None:
        self.signum = signum
        name = signal.Signals(signum).name if signum else "request"
        super().__init__(f"shutdown on {name}")


async def wait_for_signals(signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)) -> NoReturn:
    """Wait for SIGINT/SIGTERM, then raise Shutdown.

    The handlers are removed first, so a second signal kills the process.
    """
    loop = asyncio.get_running_loop()
    received: asyncio.Queue[int] = asyncio.Queue(maxsize=1)

    def on_signal(signum: int) -> None:
        if received.empty():  # a burst before the handlers are removed counts once
            received.put_nowait(signum)

    for signum in signals:
        loop.add_signal_handler(signum, on_signal, signum)
    try:
        signum = await received.get()
    finally:
        for s in signals:
            loop.remove_signal_handler(s)
    log.info("received %s, shutting down", signal.Signals(signum).name)
    raise Shutdown(signum)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every daemon takes to join the cell."""
    group = parser.add_argument_group("bus")
    group.add_argument(
        "--transport",
        default="zenoh",
        metavar="URL",
        help="zenoh[:?…], serial:///dev/ttyX?baud=115200 or memory://NAME (default: zenoh)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)",
    )
    group.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh mode (default: peer, or as the URL says)",
    )
    group.add_argument("--cell", default=DEFAULT_CELL, help=f"cell name (default: {DEFAULT_CELL})")
    group.add_argument(
        "--link",
        action="append",
        default=[],
        metavar="PARTY=URL",
        help="reach PARTY over its own transport, e.g. planner=serial:///dev/ttyUSB0 (repeatable)",
    )
    group.add_argument(
        "--open-timeout",
        dest="open_timeout_s",
        type=float,
        default=DEFAULT_OPEN_TIMEOUT_S,
        metavar="S",
        help="keep retrying to open the bus this long (default: %(default)s)",
    )


def _setting(source: object, name: str, default: Any) -> Any:
    if isinstance(source, Mapping):
        return source.get(name, default)
    return getattr(source, name, default)


def parse_links(specs: Sequence[str]) -> dict[str, str]:
    """["planner=serial:///dev/ttyUSB0", …] → {"planner": "serial:///dev/ttyUSB0"}.

    Raises:
        ValueError: a spec that is not PARTY=URL.
    """
    links: dict[str, str] = {}
    for spec in specs:
        party, sep, url = spec.partition("=")
        if not sep or not party or not url:
            raise ValueError(f"--link wants PARTY=URL, got {spec!r}")
        links[party] = url
    return links


def _transport(url: str, source: object) -> Transport:
    transport = open_transport(
        url,
        connect=_setting(source, "connect", ()) or (),
        listen=_setting(source, "listen", ()) or (),
        mode=_setting(source, "mode", None),
    )
    if isinstance(transport, ZenohTransport) and transport.lease_s is None:
        transport.lease_s = float(_setting(source, "lease_s", DEFAULT_LEASE_S))
    return transport


@asynccontextmanager
async def open_bus(source: object, party: str) -> AsyncIterator[Bus]:
    """Open the default transport and every `--link`, retrying until the deadline, and yield a Bus.

    Args:
        source: argparse namespace, config object or mapping with the `add_bus_arguments` names
            (transport, connect, listen, mode, cell, link, open_timeout_s); missing ones default.
        party: who this daemon is.
    """
    timeout_s = float(_setting(source, "open_timeout_s", DEFAULT_OPEN_TIMEOUT_S))
    links_spec = _setting(source, "link", ()) or ()
    link_urls = parse_links(links_spec) if not isinstance(links_spec, Mapping) else dict(links_spec)
    async with AsyncExitStack() as stack:
        default = _transport(str(_setting(source, "transport", "zenoh")), source)
        links = {p: open_transport(u) for p, u in link_urls.items()}
        for transport in (default, *links.values()):
            await open_retrying(transport, timeout_s)
            stack.push_async_callback(transport.close)
        bus = Bus(
            default, cell=str(_setting(source, "cell", DEFAULT_CELL)), party=party, links=links
        )
        log.info(
            "%s on %s%s",
            party,
            default.url,
            "".join(f", {p} via {t.url}" for p, t in links.items()),
        )
        yield bus
