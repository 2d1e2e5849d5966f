"""`workcell router | send | watch`: an embedded zenoh router and operator tools for the wire.

    workcell router --listen tcp/127.0.0.1:7447
    workcell send vision planner environment-changed \
        --json '{"seq": 1, "reason": "appeared", "frame_t": 0}' \
        --connect tcp/127.0.0.1:7447
    workcell watch 'workcell/rm501/**' --connect tcp/127.0.0.1:7447
    workcell watch --transport serial:///dev/ttyUSB0?baud=115200

In `--json`, a bytes field is given as {"hex": "…"} or {"base64": "…"}.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import logging
import sys
from typing import Any

import msgpack

from protocol.codec import decode
from protocol.codes import PARTIES, Code
from protocol.errors import DecodeError, LinkTimeout, TransportError
from protocol.keys import ANY, alive, everything
from protocol.messages import SCHEMA_VERSION, Message
from protocol.runtime import (
    Shutdown,
    add_bus_arguments,
    configure_logging,
    open_bus,
    wait_for_signals,
)
from protocol.transport.base import Transport
from protocol.transport.zenoh import ZenohTransport
from protocol.zenoh_cli_decoder import describe, describe_message

log = logging.getLogger(__name__)

MATCH_WAIT_S = 2.0
"""`send` waits this long for a subscriber to appear before publishing anyway."""


def _bytes_fields(value: Any) -> Any:
    """JSON → msgpack-ready: {"hex": …} / {"base64": …} become bytes."""
    if isinstance(value, dict):
        if set(value) == {"hex"}:
            return bytes.fromhex(value["hex"])
        if set(value) == {"base64"}:
            return base64.b64decode(value["base64"], validate=True)
        return {k: _bytes_fields(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_bytes_fields(v) for v in value]
    return value


def message_from_json(code: Code, payload: str) -> Message:
    """Build and check a message from JSON fields, with the codec's own checks and messages."""
    try:
        fields = _bytes_fields(json.loads(payload))
    except (json.JSONDecodeError, ValueError) as err:
        raise DecodeError(f"--json is not valid JSON: {err}") from None
    if not isinstance(fields, dict):
        raise DecodeError("--json must be a JSON object of the message's fields")
    wire = {**fields, "v": SCHEMA_VERSION, "c": code.value}
    return decode(msgpack.packb(wire, use_bin_type=True), expected=code)


async def _router(args: argparse.Namespace) -> None:
    router = ZenohTransport("router", connect=args.connect, listen=args.listen)
    async with router:
        log.info("zenoh router %s listening on %s", router.session.zid(), ", ".join(args.listen))
        print(f"router listening on {', '.join(args.listen)}", flush=True)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="router.signals")
        except* Shutdown:
            pass


async def _send(args: argparse.Namespace, msg: Message) -> None:
    async with open_bus(args, args.sender) as bus:
        try:
            await bus.wait_matched(args.recipient, msg.code, args.wait_s)
        except LinkTimeout:
            log.warning("no subscriber for %s yet; sending anyway", msg.code.value)
        await bus.send(args.recipient, msg)
        print(f"sent {describe_message(msg)}", flush=True)


async def _print_traffic(transport: Transport, keyexpr: str, count: int) -> None:
    async with transport.subscribe(keyexpr, maxsize=4096) as samples:
        print(f"watching {keyexpr} on {transport.url}", flush=True)
        seen = 0
        async for sample in samples:
            print(f"{sample.key} {describe(sample.key, sample.payload)}", flush=True)
            seen += 1
            if count and seen >= count:
                raise Shutdown()


async def _print_liveliness(transport: Transport, cell: str) -> None:
    async with transport.watch_liveliness(alive(cell, ANY)) as changes:
        async for token, is_alive in changes:
            print(f"{token} {'alive' if is_alive else 'gone'}", flush=True)


async def _watch(args: argparse.Namespace) -> None:
    async with open_bus(args, "operator") as bus:
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="watch.signals")
                if args.alive:
                    tg.create_task(_print_liveliness(bus.transport, bus.cell), name="watch.alive")
                keyexpr = args.keyexpr or everything(None)
                tg.create_task(
                    _print_traffic(bus.transport, keyexpr, args.count), name="watch.print"
                )
        except* Shutdown:
            pass


def build_parser(command: str) -> argparse.ArgumentParser:
    """The parser of one of `router`, `send`, `watch`."""
    parser = argparse.ArgumentParser(prog=f"workcell {command}")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    if command == "router":
        parser.description = "Run an embedded zenoh router (nothing else need be installed)."
        parser.add_argument(
            "--listen",
            action="append",
            default=[],
            metavar="ENDPOINT",
            help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)",
        )
        parser.add_argument(
            "--connect",
            action="append",
            default=[],
            metavar="ENDPOINT",
            help="another router to join (repeatable)",
        )
        return parser
    add_bus_arguments(parser)
    if command == "send":
        parser.description = "Publish one protocol message."
        parser.add_argument(
            "sender", choices=PARTIES, metavar="FROM", help=f"one of {', '.join(PARTIES)}"
        )
        parser.add_argument("recipient", choices=PARTIES, metavar="TO")
        parser.add_argument(
            "message",
            choices=[c.value for c in Code],
            metavar="MESSAGE",
            help="a message name, e.g. stop, environment-changed",
        )
        parser.add_argument(
            "--json", default="{}", metavar="PAYLOAD", help="the message's fields as a JSON object"
        )
        parser.add_argument(
            "--wait",
            dest="wait_s",
            type=float,
            default=MATCH_WAIT_S,
            metavar="S",
            help="wait up to S seconds for a subscriber first (default: %(default)s)",
        )
    else:
        parser.description = "Print decoded protocol traffic, one line per message."
        parser.add_argument(
            "keyexpr",
            nargs="?",
            default=None,
            metavar="KEYEXPR",
            help="key-expression to watch (default: workcell/**)",
        )
        parser.add_argument("--count", type=int, default=0, help="exit after this many messages")
        parser.add_argument(
            "--alive",
            action="store_true",
            help="also print the cell's liveliness tokens as they come and go",
        )
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell router|send|watch`; argv[0] is the command."""
    command = argv[0]
    args = build_parser(command).parse_args(argv[1:])
    configure_logging(args.verbose - 1 if command != "router" else args.verbose)
    if command == "send":
        try:
            msg = message_from_json(Code(args.message), args.json)
        except DecodeError as err:
            print(f"workcell send: bad message: {err}", file=sys.stderr)
            return 2
    status = 0
    try:
        if command == "router":
            args.listen = args.listen or ["tcp/127.0.0.1:7447"]
            asyncio.run(_router(args))
        elif command == "send":
            asyncio.run(_send(args, msg))
        else:
            asyncio.run(_watch(args))
    except* (TransportError, OSError, ValueError) as group:
        print(f"workcell {command}: {group.exceptions[0]}", file=sys.stderr)
        status = 1
    return status
