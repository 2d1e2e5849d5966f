"""`workcell monitor`: a live web page of a running cell, on 127.0.0.1.

    workcell monitor --connect tcp/127.0.0.1:7447 [--port 8765] [--cell rm501] [-v]

Joins the cell's bus as a listener (it sends nothing) and serves the page at
http://127.0.0.1:PORT/ until SIGINT or SIGTERM.  `workcell up --monitor [PORT]` starts it
beside the cell.
"""

from __future__ import annotations

import argparse
import asyncio

from protocol.runtime import add_bus_arguments, configure_logging, tcp_port
from services.monitor import DEFAULT_PORT
from services.monitor.app import MonitorOptions, run


def build_parser() -> argparse.ArgumentParser:
    """The `workcell monitor` options: the page's port and rate, and the bus options."""
    parser = argparse.ArgumentParser(prog="workcell monitor", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--port",
        type=tcp_port,
        default=DEFAULT_PORT,
        help="serve the page on 127.0.0.1:PORT (0: a free one; default %(default)s)",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=1.0 / MonitorOptions().period_s,
        metavar="HZ",
        help="page updates (snapshot and camera frame) per second (default %(default)g)",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    add_bus_arguments(parser)
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell monitor`."""
    args = build_parser().parse_args(argv[1:])
    if not args.rate > 0:
        raise ValueError(f"--rate must be > 0, got {args.rate}")
    configure_logging(args.verbose)
    asyncio.run(run(args, MonitorOptions(port=args.port, period_s=1.0 / args.rate)))
    return 0
