"""`workcell bridge`: one serial line joined to the Zenoh network as one named party.

    workcell bridge --serial serial:///dev/ttyUSB0?baud=115200 --party vision [bus args]
                    [--message CODE ...] [--no-liveliness]

The machine at the far end of the cable is party NAME (fig 3.12: one computer on an
RS-232 line while the rest of the cell is on Zenoh).  Every message addressed to NAME
on Zenoh goes down the line; every message coming up the line is checked — a workcell
key of this cell, sent by NAME, not addressed to NAME, a payload that decodes as the
key's message — and published on Zenoh unchanged.  Anything else is logged, counted and
dropped; the bridge keeps running.  `--message` restricts what goes down the line (the
controller's G64 hookup needs only g64-reply).

Liveliness is mirrored both ways: NAME's heartbeat on the line becomes NAME's token on
Zenoh, and every other party's Zenoh token becomes a heartbeat on the line, so watchdogs
on either side see the truth (`--no-liveliness` for a party that is on Zenoh already,
like the controller behind its G64 line).

On the network the bridge *is* NAME: it authenticates as NAME (`NAME@CELL`, or `--user`),
so the router lets it say only what NAME may (`protocol.acl`), and it holds no token of
its own (a "bridge" token would be NAME declaring another party's liveliness).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from collections.abc import Collection

from protocol.codec import decode
from protocol.codes import PARTIES, Code
from protocol.errors import DecodeError, TransportError
from protocol.keys import addressed_to, alive, everything, parse
from protocol.runtime import (
    Shutdown,
    add_bus_arguments,
    bus_config_from_args,
    configure_logging,
    open_bus,
    wait_for_signals,
)
from protocol.transport import Transport, TransportStats, open_transport, serial_port

log = logging.getLogger(__name__)

STATS_PERIOD_S = 10.0


class Bridge:
    """Moves raw (key, payload) pairs between a serial transport and the Zenoh transport.

    Args:
        zenoh: the network side (opened by the caller).
        line: the serial side (opened by the caller).
        cell: the cell this line belongs to.
        party: who is at the far end of the line.
        down_codes: the messages sent down the line (empty = all addressed to `party`).
    """

    def __init__(
        self,
        zenoh: Transport,
        line: Transport,
        *,
        cell: str,
        party: str,
        down_codes: Collection[Code] = (),
    ) -> None:
        if party not in PARTIES:
            raise ValueError(f"unknown party {party!r}; parties are {', '.join(PARTIES)}")
        self.zenoh, self.line = zenoh, line
        self.cell, self.party = cell, party
        self.down_codes = frozenset(down_codes)
        self.down = TransportStats()
        self.up = TransportStats()

    async def run_down(self) -> None:
        """Zenoh → line: everything addressed to the party (filtered by `down_codes`)."""
        async with self.zenoh.subscribe(
            addressed_to(self.cell, self.party), maxsize=1024
        ) as samples:
            async for sample in samples:
                self.down.received += 1
                try:
                    code = parse(sample.key).code
                except DecodeError as err:
                    self.down.reject("bad key")
                    log.warning("down: dropped %s: %s", sample.key, err)
                    continue
                if self.down_codes and code not in self.down_codes:
                    continue
                await self.line.publish(sample.key, sample.payload)
                self.down.sent += 1

    async def run_up(self) -> None:
        """Line → Zenoh: checked messages from the party, published unchanged."""
        async with self.line.subscribe(everything(), maxsize=1024) as samples:
            async for sample in samples:
                self.up.received += 1
                reason, detail = self._check_up(sample.key, sample.payload)
                if reason:
                    self.up.reject(reason)
                    log.warning("up: dropped %s (%s): %s", sample.key, reason, detail)
                    continue
                await self.zenoh.publish(sample.key, sample.payload)
                self.up.sent += 1

    def _check_up(self, keyexpr: str, payload: bytes) -> tuple[str, str]:
        """Why a line message may not go on: (counted reason, detail); ("", "") = it may."""
        try:
            key = parse(keyexpr)
            decode(payload, expected=key.code)
        except DecodeError as err:
            return "undecodable", str(err)
        if key.cell != self.cell:
            return "wrong cell", f"cell {key.cell!r} is not this bridge's {self.cell!r}"
        if key.sender != self.party:
            return "wrong sender", f"sender {key.sender!r} on {self.party!r}'s line"
        if key.recipient == self.party:
            return "loop", "addressed to the line's own party"
        return "", ""

    def summary(self) -> str:
        """Counters for the log."""
        return (
            f"down {self.down.sent}/{self.down.received} (rejected {self.down.rejected}), "
            f"up {self.up.sent}/{self.up.received}"
            f" (rejected {self.up.rejected} {self.up.reasons or ''})"
        )


async def mirror_liveliness(
    source: Transport, target: Transport, pattern: str, skip: str = ""
) -> None:
    """Hold a token on `target` for each token matching `pattern` alive on `source`, but `skip`."""
    held: dict[str, asyncio.Task[None]] = {}

    async def hold(keyexpr: str) -> None:
        async with target.liveliness_token(keyexpr):
            await asyncio.Event().wait()

    try:
        async with source.watch_liveliness(pattern) as changes:
            async for keyexpr, is_alive in changes:
                if keyexpr == skip:
                    continue
                if is_alive and keyexpr not in held:
                    held[keyexpr] = asyncio.create_task(
                        hold(keyexpr), name=f"bridge.token[{keyexpr}]"
                    )
                    log.info("liveliness: %s is up (mirrored)", keyexpr)
                elif not is_alive and keyexpr in held:
                    held.pop(keyexpr).cancel()
                    log.info("liveliness: %s is gone (mirrored)", keyexpr)
    finally:
        for task in held.values():
            task.cancel()
        await asyncio.gather(*held.values(), return_exceptions=True)


async def _report(bridge: Bridge) -> None:
    while True:
        await asyncio.sleep(STATS_PERIOD_S)
        log.info("bridge %s: %s", bridge.party, bridge.summary())


async def run(args: argparse.Namespace) -> None:
    """Open both sides and move messages until SIGINT/SIGTERM."""
    codes = [Code(name) for name in args.message]
    async with (
        open_bus(bus_config_from_args(args), args.party) as bus,
        open_transport(args.serial) as line,
    ):
        bridge = Bridge(bus.transport, line, cell=bus.cell, party=args.party, down_codes=codes)
        log.info("bridge: %s is party %r of cell %r", args.serial, args.party, bus.cell)
        try:
            async with asyncio.TaskGroup() as tg:
                if args.liveliness:
                    party_token = alive(bus.cell, args.party)
                    tg.create_task(
                        mirror_liveliness(line, bus.transport, party_token),
                        name="bridge.alive.up",
                    )
                    tg.create_task(
                        mirror_liveliness(
                            bus.transport, line, alive(bus.cell, "*"), skip=party_token
                        ),
                        name="bridge.alive.down",
                    )
                tg.create_task(bridge.run_down(), name="bridge.down")
                tg.create_task(bridge.run_up(), name="bridge.up")
                tg.create_task(_report(bridge), name="bridge.stats")
                tg.create_task(wait_for_signals(), name="bridge.signals")
        except* Shutdown:
            pass
        log.info("bridge %s stopped: %s", args.party, bridge.summary())


def build_parser() -> argparse.ArgumentParser:
    """The `workcell bridge` options (plus the common bus arguments)."""
    parser = argparse.ArgumentParser(prog="workcell bridge", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--serial",
        required=True,
        help="the line: serial:///dev/ttyUSB0?baud=115200, /dev/ttyUSB0, or a pyserial URL "
        "(rfc2217://HOST:PORT, socket://HOST:PORT …)",
    )
    parser.add_argument(
        "--party", required=True, choices=PARTIES, help="who is at the far end of the line"
    )
    parser.add_argument(
        "--message",
        action="append",
        default=[],
        choices=[c.value for c in Code],
        help="send only these messages down the line (repeatable; default all)",
    )
    parser.add_argument(
        "--no-liveliness",
        dest="liveliness",
        action="store_false",
        help="do not mirror liveliness tokens (the party is on Zenoh already)",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_bus_arguments(parser)
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell bridge`."""
    args = build_parser().parse_args(argv[1:])
    configure_logging(args.verbose)
    try:
        line = serial_port(args.serial)
    except ValueError as err:
        log.error("--serial: %s", err)
        return 2
    if line is None:
        log.error(
            "--serial must be a serial line (serial://PATH, a device path or a pyserial URL), "
            "got %r",
            args.serial,
        )
        return 2
    status = 0
    try:
        asyncio.run(run(args))
    except* (TransportError, OSError) as group:
        log.error("bridge failed: %s", group.exceptions[0])
        status = 1
    return status
