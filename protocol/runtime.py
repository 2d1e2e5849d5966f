"""Daemon plumbing every service shares: logging, signals, bus arguments, opening the bus.

The bus settings are parsed once, from the command line, into one frozen `BusConfig`
(`bus_config_from_args`) that every daemon, the launcher and the CLI hand to `open_bus`.

async def run(cfg):
    async with open_bus(cfg.bus, "planner") as bus, bus.announce():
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
from collections.abc import AsyncIterator, Sequence
from contextlib import AsyncExitStack, asynccontextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NoReturn

import zenoh

from protocol.acl import OBSERVER
from protocol.bus import Bus
from protocol.credentials import Credentials, credentials_from, user_name, users_file
from protocol.errors import TransportError
from protocol.keys import ANY, DEFAULT_CELL, key
from protocol.transport import open_transport
from protocol.transport.base import Transport, open_retrying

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


def joint_angles(text: str) -> tuple[float, float, float]:
    """An argparse type: "t1,t2,t3" in degrees → a configuration (`--goal`, `--from` …)."""
    parts = [p for p in text.replace(" ", "").split(",") if p]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"a configuration is three angles t1,t2,t3, got {text!r}")
    try:
        a, b, c = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"angles must be numbers, got {text!r}") from None
    return (a, b, c)


def tcp_port(text: str) -> int:
    """An argparse type: a TCP port number, 0 (pick a free one) to 65535."""
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0-65535, got {port}")
    return port


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every daemon takes to join the cell (read back by `bus_config_from_args`)."""
    group = parser.add_argument_group("bus")
    group.add_argument(
        "--transport",
        default="zenoh",
        metavar="URL",
        help="zenoh[:?…]; a serial line: serial:///dev/ttyX?baud=115200, /dev/ttyX or a "
        "pyserial URL (rfc2217://HOST:PORT, socket://HOST:PORT …); memory://NAME "
        "(default: zenoh)",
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
        help="zenoh endpoint to listen on (repeatable; default: a peer on tcp/127.0.0.1:0)",
    )
    group.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh mode (default: client with --connect, else peer or as the URL says)",
    )
    group.add_argument(
        "--scout",
        action="store_true",
        help="zenoh multicast scouting on the LAN (default off: explicit endpoints only)",
    )
    group.add_argument("--cell", default=DEFAULT_CELL, help=f"cell name (default: {DEFAULT_CELL})")
    group.add_argument(
        "--link",
        action="append",
        default=[],
        metavar="PARTY=URL",
        help="reach PARTY over its own transport, e.g. planner=/dev/ttyUSB0 (repeatable)",
    )
    group.add_argument(
        "--open-timeout",
        dest="open_timeout_s",
        type=float,
        default=DEFAULT_OPEN_TIMEOUT_S,
        metavar="S",
        help="keep retrying to open the bus this long (default: %(default)s)",
    )
    group.add_argument(
        "--credentials",
        type=Path,
        default=None,
        metavar="FILE",
        help="users file holding this party's user:password line (default: the cell's, "
        "$XDG_STATE_HOME/workcell/CELL/users, if it exists)",
    )
    group.add_argument(
        "--user",
        default=None,
        metavar="NAME",
        help="zenoh user to authenticate as (default: PARTY@CELL)",
    )
    group.add_argument(
        "--no-auth",
        dest="auth",
        action="store_false",
        help="no credentials (a router without access control refuses a session that has some)",
    )


@dataclass(frozen=True, slots=True)
class BusConfig:
    """How a daemon joins the cell: the `add_bus_arguments` settings, parsed once.

    Args:
        transport: the default transport's URL (`protocol.transport.open_transport`).
        connect: zenoh endpoints to connect to.
        listen: zenoh endpoints to listen on (none: loopback, see `ZenohTransport`).
        mode: zenoh mode; None: client if `connect` is given, else peer or as the URL says.
        cell: the `<cell>` part of every key.
        links: (party, URL) pairs: reach that party over its own transport.
        open_timeout_s: keep retrying to open each transport this long.
        lease_s: zenoh link lease, short so a hung daemon's token goes within seconds.
        credentials: users file with this party's line; None: the cell's default file
            (`protocol.credentials.users_file`), if there is one.
        user: the zenoh user; None: `<party>@<cell>`.
        auth: False: open without credentials.
        scout: zenoh multicast scouting on the LAN.
    """

    transport: str = "zenoh"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None
    cell: str = DEFAULT_CELL
    links: tuple[tuple[str, str], ...] = ()
    open_timeout_s: float = DEFAULT_OPEN_TIMEOUT_S
    lease_s: float = DEFAULT_LEASE_S
    credentials: Path | None = None
    user: str | None = None
    auth: bool = True
    scout: bool = False

    def __post_init__(self) -> None:
        if self.mode not in (None, "peer", "client"):
            raise ValueError(f"bus mode must be peer or client, got {self.mode!r}")
        for name in ("open_timeout_s", "lease_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"bus {name} must be > 0, got {getattr(self, name)!r}")
        key(self.cell, ANY, ANY, ANY)  # a valid key chunk, or ValueError

    @property
    def zenoh_mode(self) -> str | None:
        """The mode asked for; with `connect` and none asked, "client".

        Why not peer: peers also mesh directly with one another, around the router and so
        around its access control; a party that joins a router is the router's client.
        """
        return self.mode or ("client" if self.connect else None)

    def as_observer(self) -> BusConfig:
        """This config logging in as the cell's read-only observer (unless a `user` is set):
        for tools that only listen (`workcell watch`, the monitor); the router lets them
        receive the whole cell and put nothing."""
        return replace(self, user=self.user or user_name(self.cell, OBSERVER))

    def credentials_for(self, party: str) -> Credentials | None:
        """The credentials `party` authenticates with; None: none (no file, or `auth` off).

        Raises:
            TransportError: a file that was asked for cannot be read or has no such user.
        """
        if not self.auth:
            return None
        path = self.credentials or users_file(self.cell)
        if self.credentials is None and not path.exists():
            log.info("no credentials file %s: opening the bus without credentials", path)
            return None
        user = self.user or user_name(self.cell, party)
        try:
            return credentials_from(path, user)
        except (OSError, ValueError) as err:
            raise TransportError(f"credentials of {user}: {err}") from err

    def link(self, party: str, url: str) -> Transport:
        """A transport for `url` as `party`, with this config's credentials, lease and scouting
        (a `--link`, or the controller's `--g64` register map)."""
        return open_transport(
            url, credentials=self.credentials_for(party), scout=self.scout, lease_s=self.lease_s
        )


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The `add_bus_arguments` options as a BusConfig.

    Raises:
        ValueError: a bad `--link` or setting.
    """
    return BusConfig(
        transport=args.transport,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        mode=args.mode,
        cell=args.cell,
        links=tuple(parse_links(args.link).items()),
        open_timeout_s=args.open_timeout_s,
        credentials=args.credentials,
        user=args.user,
        auth=args.auth,
        scout=args.scout,
    )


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


@asynccontextmanager
async def open_bus(config: BusConfig, party: str) -> AsyncIterator[Bus]:
    """Open the default transport and every link, retrying until the deadline, and yield a Bus.

    Args:
        config: how to join (`bus_config_from_args`).
        party: who this daemon is; it authenticates as `party@cell` unless `config.user`.

    Raises:
        TransportError: a transport did not open within `config.open_timeout_s`, or the
            credentials cannot be read.
    """
    async with AsyncExitStack() as stack:
        default = open_transport(
            config.transport,
            connect=config.connect,
            listen=config.listen,
            mode=config.zenoh_mode,
            credentials=config.credentials_for(party),
            scout=config.scout,
            lease_s=config.lease_s,
        )
        links = {p: config.link(party, url) for p, url in config.links}
        for transport in (default, *links.values()):
            await open_retrying(transport, config.open_timeout_s)
            stack.push_async_callback(transport.close)
        bus = Bus(default, cell=config.cell, party=party, links=links)
        log.info(
            "%s on %s%s",
            party,
            default.url,
            "".join(f", {p} via {t.url}" for p, t in links.items()),
        )
        yield bus
