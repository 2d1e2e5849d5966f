"""`workcell sim` (the simulator daemon) and `workcell render` (one camera frame, offline)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

import cv2

from cell.camera import CameraCalibration
from cell.robot import as_configurations, in_limits
from cell.scene import load_scene
from protocol.errors import TransportError
from protocol.runtime import add_bus_arguments, bus_config_from_args, configure_logging
from protocol.tomlconfig import add_print_config_argument
from sim.camera import Camera, CameraNoise

log = logging.getLogger(__name__)


def _pose(text: str) -> tuple[float, float, float]:
    """'t1,t2,t3' in degrees, inside the joint limits."""
    try:
        values = [float(v) for v in text.split(",")]
        q = as_configurations(values)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"--pose wants t1,t2,t3 in degrees, got {text!r}") from err
    if not in_limits(q)[0]:
        raise argparse.ArgumentTypeError(f"--pose {text} is outside the joint limits")
    return (float(q[0, 0]), float(q[0, 1]), float(q[0, 2]))


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def render_main(argv: list[str]) -> int:
    """`workcell render --scene FILE [--pose t1,t2,t3] [--width W --height H] --out FRAME.png`."""
    parser = argparse.ArgumentParser(
        prog="workcell render", description="Render one overhead camera frame of a scene."
    )
    parser.add_argument(
        "--scene", type=Path, required=True, help="scene TOML (obstacles; see cell/scene.py)"
    )
    parser.add_argument(
        "--pose",
        type=_pose,
        default=None,
        help="arm configuration t1,t2,t3 in degrees (default: no arm)",
    )
    parser.add_argument(
        "--width",
        type=int,
        default=CameraCalibration().width_px,
        help="columns (default: %(default)s)",
    )
    parser.add_argument(
        "--height",
        type=int,
        default=CameraCalibration().height_px,
        help="rows (default: %(default)s)",
    )
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default: %(default)s)")
    parser.add_argument("--clean", action="store_true", help="even lighting, no noise")
    parser.add_argument("--out", type=Path, required=True, help="image file to write (PNG)")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    args = parser.parse_args(argv[1:])
    configure_logging(args.verbose - 1)
    try:
        scene = load_scene(args.scene)
        calibration = CameraCalibration().for_resolution(args.width, args.height)
    except (OSError, ValueError) as err:
        print(f"workcell render: {err}", file=sys.stderr)
        return 2
    noise = CameraNoise.clean() if args.clean else CameraNoise()
    image = Camera(calibration, noise, seed=args.seed).render(scene.obstacles, args.pose)
    if not cv2.imwrite(str(args.out), image):
        print(f"workcell render: could not write {args.out}", file=sys.stderr)
        return 1
    log.info(
        "wrote %s (%dx%d, %d obstacles)", args.out, args.width, args.height, len(scene.obstacles)
    )
    return 0


def sim_main(argv: list[str]) -> int:
    """`workcell sim --scenario FILE [--rate-hz HZ] [--speed X | --lockstep] [--serial-g64]
    [--contacts FILE] [--watchdog-ms MS]`; `workcell sim [--scenario FILE] --print-config`
    prints the scenario's settings (`sim.scenario.settings_toml`) and exits."""
    from protocol.g64.watchdog import DEFAULT_WATCHDOG_S
    from sim.daemon import SimConfig, run  # the daemon pulls in the bus; render does not need it
    from sim.scenario import load_scenario, parse_scenario, settings_toml

    parser = argparse.ArgumentParser(prog="workcell sim", description="Run the simulator daemon.")
    parser.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="scenario TOML (see sim/README.md; required but for --print-config)",
    )
    parser.add_argument(
        "--rate-hz", type=_positive, default=1000.0, help="physics rate (default: %(default)s)"
    )
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument(
        "--speed",
        type=_positive,
        default=1.0,
        help="simulated seconds per wall second (default: 1, real time)",
    )
    timing.add_argument(
        "--lockstep",
        action="store_true",
        help="advance only when the controller reads the encoders, one servo period per cycle",
    )
    parser.add_argument(
        "--lockstep-dt",
        dest="lockstep_dt_s",
        type=_positive,
        default=0.01,
        metavar="S",
        help="simulated time per lock-step cycle (default: %(default)s s)",
    )
    parser.add_argument(
        "--duration",
        dest="duration_s",
        type=_positive,
        default=None,
        metavar="S",
        help="stop after S simulated seconds (default: run until SIGINT/SIGTERM)",
    )
    parser.add_argument(
        "--watchdog-ms",
        type=_positive,
        default=DEFAULT_WATCHDOG_S * 1e3,
        metavar="MS",
        help="drive watchdog: zero drive after MS of simulated time without a DAC write"
        " (default: %(default)g, three 100 Hz servo periods)",
    )
    parser.add_argument(
        "--serial-g64",
        action="store_true",
        help="also emulate the serial G64 bridge on a pseudo-terminal (prints its path)",
    )
    parser.add_argument(
        "--contacts",
        type=Path,
        default=None,
        metavar="FILE",
        help="append every contact to FILE (JSON Lines) as it begins, flushed at once",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_print_config_argument(parser, read_back="--scenario")
    add_bus_arguments(parser)
    args = parser.parse_args(argv[1:])
    if args.scenario is None and not args.print_config:
        parser.error("the following arguments are required: --scenario")
    configure_logging(args.verbose)
    try:
        scenario = parse_scenario({}) if args.scenario is None else load_scenario(args.scenario)
        if args.print_config:
            print(settings_toml(scenario), end="")
            return 0
        cfg = SimConfig(
            rate_hz=args.rate_hz,
            speed=args.speed,
            lockstep_dt_s=args.lockstep_dt_s if args.lockstep else None,
            duration_s=args.duration_s,
            serial_g64=args.serial_g64,
            contacts_file=args.contacts,
            watchdog_s=args.watchdog_ms / 1e3,
            bus=bus_config_from_args(args),
        )
    except (OSError, ValueError) as err:
        print(f"workcell sim: {err}", file=sys.stderr)
        return 2
    try:
        asyncio.run(run(cfg, scenario))
    except TransportError as err:  # e.g. no router within --open-timeout
        print(f"workcell sim: {err}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str]) -> int:
    """Entry point for both commands; argv[0] is the command name."""
    if argv and argv[0] == "render":
        return render_main(argv)
    return sim_main(argv)
