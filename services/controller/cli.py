"""`workcell controller --g64 URL [--config PATH] [bus options]`: run the controller daemon.

`workcell controller [--config PATH] [--no-calibrate] [--no-idle] --print-config` prints
the configuration it would run with (no --g64 needed) and exits.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
from pathlib import Path

from protocol.runtime import add_bus_arguments, bus_config_from_args, configure_logging
from protocol.tomlconfig import add_print_config_argument
from services.controller.app import RunOptions, run
from services.controller.config import config_toml, load_config

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The command's options."""
    parser = argparse.ArgumentParser(
        prog="workcell controller",
        description="The controller daemon: supervisory, strategic and joint servo levels "
        "over a G64 register map.",
    )
    parser.add_argument(
        "--g64",
        metavar="URL",
        help="the arm's register map (required but for --print-config): "
        "zenoh[:?connect=…] (the sim daemon); a serial line to the serial bridge: "
        "serial:///dev/ttyX?baud=…, /dev/ttyX or a pyserial URL (rfc2217://HOST:PORT …); "
        "memory:// (an inert in-process map)",
    )
    parser.add_argument(
        "--config", type=Path, default=None, help="controller TOML (default: built-in)"
    )
    parser.add_argument(
        "--no-calibrate", action="store_true", help="skip the limit-switch calibration"
    )
    parser.add_argument(
        "--no-idle", action="store_true", help="no simulated task while no path is pending"
    )
    parser.add_argument(
        "--unthrottled",
        action="store_true",
        help="run cycles back to back (time = cycles × period): only against a lock-step sim",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv debug)"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings only")
    add_print_config_argument(parser)
    add_bus_arguments(parser)
    return parser


def main(argv: list[str]) -> int:
    """Entry point; argv[0] is the command name."""
    parser = build_parser()
    args = parser.parse_args(argv[1:])
    if args.g64 is None and not args.print_config:
        parser.error("the following arguments are required: --g64")
    configure_logging(-1 if args.quiet else args.verbose)
    try:
        cfg = load_config(args.config)
    except (OSError, ValueError) as err:
        log.error("bad configuration: %s", err)
        return 2
    if args.no_calibrate:
        cfg = dataclasses.replace(
            cfg, calibration=dataclasses.replace(cfg.calibration, enabled=False)
        )
    if args.no_idle:
        cfg = dataclasses.replace(cfg, idle=dataclasses.replace(cfg.idle, enabled=False))
    if args.print_config:
        print(config_toml(cfg), end="")
        return 0
    failed = False
    try:
        asyncio.run(
            run(
                cfg,
                RunOptions(
                    g64_url=args.g64,
                    bus=bus_config_from_args(args),
                    throttled=not args.unthrottled,
                ),
            )
        )
    except* Exception as group:  # a fault: the DACs are already at zero drive
        log.error("controller fault: %s", "; ".join(repr(e) for e in group.exceptions))
        failed = True
    return 1 if failed else 0
