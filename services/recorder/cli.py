"""`workcell record` and `workcell replay`: the cell's messages to an MCAP file, and back.

    workcell record --out RUN.mcap [--duration S] --connect tcp/127.0.0.1:7447 [--cell rm501]
    workcell replay RUN.mcap [--speed X] [--only vision,planner] --connect tcp/127.0.0.1:7447

`record` joins the cell as the read-only observer and writes every `workcell/<cell>/**`
message until SIGINT/SIGTERM or the end of `--duration`, then finishes the file.
`replay` puts the recorded wire messages back onto the bus as their senders, at the
recorded timing divided by `--speed`, and exits when the last one is sent.
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from protocol.runtime import add_bus_arguments, configure_logging
from services.recorder import record, replay


def _positive(text: str) -> float:
    """An argparse type: a number > 0."""
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def build_parser(command: str) -> argparse.ArgumentParser:
    """The parser of `record` or `replay`."""
    parser = argparse.ArgumentParser(prog=f"workcell {command}")
    if command == "record":
        parser.description = (
            "Record every message of the cell (as the read-only observer) to an MCAP file."
        )
        parser.add_argument(
            "--out", type=Path, required=True, metavar="RUN.mcap", help="the file to write"
        )
        parser.add_argument(
            "--duration",
            type=_positive,
            default=None,
            metavar="S",
            help="stop after S wall-clock seconds (default: at SIGINT/SIGTERM)",
        )
    else:
        parser.description = (
            "Put a recording's wire messages back onto the bus, as their senders, "
            "at the recorded timing."
        )
        parser.add_argument("recording", type=Path, metavar="RUN.mcap", help="the recording")
        parser.add_argument(
            "--speed",
            type=_positive,
            default=1.0,
            metavar="X",
            help="replay X times as fast as recorded (default %(default)g)",
        )
        parser.add_argument(
            "--only",
            default=None,
            metavar="PARTIES",
            help="replay only the messages these senders sent, e.g. vision,planner",
        )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    add_bus_arguments(parser)
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell record` and `workcell replay`; argv[0] is the command."""
    command = argv[0]
    args = build_parser(command).parse_args(argv[1:])
    configure_logging(-1 if args.quiet else args.verbose)
    asyncio.run(record.run(args) if command == "record" else replay.run(args))
    return 0
