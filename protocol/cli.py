"""`workcell router | send | watch | acl`: an embedded zenoh router and tools for the wire.

    workcell router --listen tcp/127.0.0.1:7447 [--cell rm501 ...] [--no-acl]
    workcell send vision planner environment-changed \
        --json '{"seq": 1, "reason": "appeared", "frame_t": 0}' \
        --connect tcp/127.0.0.1:7447
    workcell watch 'workcell/rm501/**' --connect tcp/127.0.0.1:7447
    workcell watch --transport serial:///dev/ttyUSB0?baud=115200
    workcell acl --cell rm501 --listen tcp/0.0.0.0:7447 --out deploy
    workcell acl --cell rm501 --observer observer.json5

The router authenticates every session (user/password, `protocol.credentials`) and
enforces the access table of `protocol.acl` (default deny), unless `--no-acl`.  `send`
authenticates as its FROM party, `watch` as the read-only observer.

In `--json`, a bytes field is given as {"hex": "…"} or {"base64": "…"}.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import logging
import sys
import tempfile
from collections.abc import Sequence
from contextlib import AsyncExitStack
from pathlib import Path
from typing import Any

import msgpack

from protocol.acl import OBSERVER, ROLES, router_config_json5, router_options
from protocol.codec import decode
from protocol.codes import PARTIES, Code
from protocol.credentials import (
    Credentials,
    ensure_users,
    format_users,
    user_name,
    users_file,
    write_private,
)
from protocol.errors import DecodeError, LinkTimeout, TransportError
from protocol.keys import ANY, DEFAULT_CELL, alive, everything
from protocol.messages import SCHEMA_VERSION, Message
from protocol.runtime import (
    DEFAULT_LEASE_S,
    Shutdown,
    add_bus_arguments,
    bus_config_from_args,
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

COMPOSE_DICTIONARY = "/run/secrets/workcell-users"
"""Where compose.yaml mounts the router's users file (the `workcell-users` secret)."""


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


def cell_users(cells: Sequence[str], path: Path | None = None) -> dict[str, str]:
    """Every role's user of `cells`, from `path` (one file for them all) or each cell's own
    file (`protocol.credentials.users_file`); made with fresh passwords on first use."""
    users: dict[str, str] = {}
    for cell in cells:
        users |= ensure_users(path or users_file(cell), cell, ROLES)
    return users


async def _router(args: argparse.Namespace) -> None:
    async with AsyncExitStack() as stack:
        if args.acl:
            # zenoh reads the dictionary when the session opens: a private copy of the cells'
            # users lives only that long.
            with tempfile.TemporaryDirectory(prefix="workcell-router-") as private:
                dictionary = Path(private) / "users"
                write_private(dictionary, format_users(cell_users(args.cell, args.credentials)))
                options = router_options(args.cell, str(dictionary))
                router = ZenohTransport(
                    "router", connect=args.connect, listen=args.listen, options=options
                )
                await stack.enter_async_context(router)
            guard = f"access control for cell(s) {', '.join(args.cell)}"
        else:
            router = ZenohTransport("router", connect=args.connect, listen=args.listen)
            await stack.enter_async_context(router)
            guard = "NO access control (anyone who reaches it can command the cell)"
            log.warning("router without authentication or access control (--no-acl)")
        log.info("zenoh router %s listening on %s", router.session.zid(), ", ".join(args.listen))
        print(f"router listening on {', '.join(args.listen)}; {guard}", flush=True)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="router.signals")
        except* Shutdown:
            pass


async def _send(args: argparse.Namespace, msg: Message) -> None:
    async with open_bus(bus_config_from_args(args), args.sender) as bus:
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
    # Only listens: the read-only observer's credentials do (the Bus party is never used).
    async with open_bus(bus_config_from_args(args).as_observer(), "operator") as bus:
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="watch.signals")
                if args.alive:
                    tg.create_task(_print_liveliness(bus.transport, bus.cell), name="watch.alive")
                keyexpr = args.keyexpr or everything(bus.cell)
                tg.create_task(
                    _print_traffic(bus.transport, keyexpr, args.count), name="watch.print"
                )
        except* Shutdown:
            pass


def _write_acl(args: argparse.Namespace) -> None:
    """`workcell acl`: the deploy directory's router config and secrets, an observer config."""
    users = cell_users(args.cell, args.credentials)
    if args.out is not None:
        config = router_config_json5(args.cell, args.dictionary, args.listen, DEFAULT_LEASE_S)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "zenohd.json5").write_text(config)
        secrets = args.out / "credentials"
        write_private(secrets / "users", format_users(users))
        for user, password in users.items():  # one secret per party: it sees only its own
            write_private(secrets / user, format_users({user: password}))
        print(f"wrote {args.out / 'zenohd.json5'} and {len(users) + 1} secrets in {secrets}")
    if args.observer is not None:
        user = user_name(args.cell[0], OBSERVER)
        observer = Credentials(user, users[user])
        client = {
            "mode": "client",
            "connect": {"endpoints": args.connect},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {
                "auth": {"usrpwd": {"user": observer.user, "password": observer.password}}
            },
        }
        write_private(args.observer, json.dumps(client, indent=2) + "\n")
        print(f"wrote {args.observer}: a zenoh client config for {user} (read-only)")


def _acl_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write a zenohd config enforcing the cell's access table (for compose), its secrets, "
        "or a zenoh client config for the read-only observer."
    )
    _cells_and_credentials(parser)
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="write DIR/zenohd.json5 and DIR/credentials/",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="the router's endpoints in its config (repeatable; default tcp/127.0.0.1:7447)",
    )
    parser.add_argument(
        "--dictionary",
        default=COMPOSE_DICTIONARY,
        metavar="PATH",
        help="where the router will find the users file (default: %(default)s)",
    )
    parser.add_argument(
        "--observer",
        type=Path,
        default=None,
        metavar="FILE",
        help="write a zenoh client config logging in as the (first) cell's observer",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="the observer config's router (repeatable; default tcp/127.0.0.1:7447)",
    )


def _cells_and_credentials(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--cell",
        action="append",
        default=[],
        metavar="NAME",
        help=f"a cell the router serves (repeatable; default {DEFAULT_CELL})",
    )
    parser.add_argument(
        "--credentials",
        type=Path,
        default=None,
        metavar="FILE",
        help="one users file for every cell (default: each cell's own, "
        "$XDG_STATE_HOME/workcell/CELL/users, made on first use)",
    )


def build_parser(command: str) -> argparse.ArgumentParser:
    """The parser of one of `router`, `send`, `watch`, `acl`."""
    parser = argparse.ArgumentParser(prog=f"workcell {command}")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    if command == "acl":
        _acl_parser(parser)
        return parser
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
        _cells_and_credentials(parser)
        parser.add_argument(
            "--no-acl",
            dest="acl",
            action="store_false",
            help="no authentication and no access control: anyone who reaches it commands the cell",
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
            help="key-expression to watch (default: the cell's, workcell/CELL/**)",
        )
        parser.add_argument("--count", type=int, default=0, help="exit after this many messages")
        parser.add_argument(
            "--alive",
            action="store_true",
            help="also print the cell's liveliness tokens as they come and go",
        )
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell router|send|watch|acl`; argv[0] is the command."""
    command = argv[0]
    args = build_parser(command).parse_args(argv[1:])
    configure_logging(args.verbose - 1 if command != "router" else args.verbose)
    if command in ("router", "acl"):
        args.cell = args.cell or [DEFAULT_CELL]
        args.listen = args.listen or ["tcp/127.0.0.1:7447"]
    if command == "acl":
        args.connect = args.connect or ["tcp/127.0.0.1:7447"]
        if args.out is None and args.observer is None:
            print(
                "workcell acl: nothing to do; give --out DIR and/or --observer FILE",
                file=sys.stderr,
            )
            return 2
    if command == "send":
        try:
            msg = message_from_json(Code(args.message), args.json)
        except DecodeError as err:
            print(f"workcell send: bad message: {err}", file=sys.stderr)
            return 2
    status = 0
    try:
        if command == "acl":
            _write_acl(args)
        elif command == "router":
            asyncio.run(_router(args))
        elif command == "send":
            asyncio.run(_send(args, msg))
        else:
            asyncio.run(_watch(args))
    except* (TransportError, OSError, ValueError) as group:
        print(f"workcell {command}: {group.exceptions[0]}", file=sys.stderr)
        status = 1
    return status
