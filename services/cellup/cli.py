"""`workcell up`: the whole cell on this machine, with one live console.

    workcell up [--scenario FILE] [--duration S] [--report REPORT.json] [--plot PNG]
                [--contacts FILE] [--cell NAME] [--port P] [--serial-links] [--serial-g64]
                [--monitor [PORT]] [--record RUN.mcap] [-v]

An embedded router on a free loopback port, then the sim, vision, planner and
controller as separate processes in client mode; the scenario's [[task]] entries go to
the planner at their times.  A daemon that dies is restarted with back-off.  Ctrl-C or
SIGTERM (or the end of --duration) stops the controller first (it parks and zeroes its
DACs), then the rest, then the router.

Exit status: 0 a clean run; 1 the cell did not come up; 2 bad input (no such scenario);
3 the sim recorded a collision (its ground truth, SIM-EVENTs and its own contact file).
--monitor also serves the live web page (`workcell monitor`) on http://127.0.0.1:PORT/;
--record also records every message of the cell to an MCAP file (`workcell record`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
from collections.abc import Sequence
from pathlib import Path

from protocol.messages import Task
from protocol.runtime import Shutdown, configure_logging, tcp_port, wait_for_signals
from services.cellup.console import Console
from services.cellup.runner import Cell, CellOptions, default_scenario
from services.monitor import DEFAULT_PORT as MONITOR_PORT

log = logging.getLogger(__name__)

EXIT_COLLISION = 3
"""`workcell up`'s exit status when the sim recorded a collision."""


def scenario_tasks(path: Path) -> tuple[tuple[float, Task], ...]:
    """The scenario's [[task]] entries as (seconds after the sim started, TASK message)."""
    from sim.scenario import load_scenario  # the operator reads the scenario file, as the sim does

    return load_scenario(path).task_messages


def build_parser() -> argparse.ArgumentParser:
    """The `workcell up` options."""
    parser = argparse.ArgumentParser(prog="workcell up", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="scenario TOML (default: the §6.6 demonstration)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of wall-clock time (the sim's --duration counts simulated time)",
    )
    parser.add_argument(
        "--report", type=Path, default=None, help="write the JSON report here at the end"
    )
    parser.add_argument(
        "--plot", type=Path, default=None, help="joint angles and motor currents over time (PNG)"
    )
    parser.add_argument(
        "--contacts",
        type=Path,
        default=None,
        metavar="FILE",
        help="keep the sim's own contact list here (JSON Lines; default: a temporary file)",
    )
    parser.add_argument(
        "--cell", default="rm501", help="the <cell> part of every key (default rm501)"
    )
    parser.add_argument(
        "--port", type=tcp_port, default=0, help="router port on 127.0.0.1 (default: a free one)"
    )
    parser.add_argument(
        "--serial-links", action="store_true", help="inter-daemon links on pty cables (fig 3.12)"
    )
    parser.add_argument(
        "--serial-g64",
        "--g64-serial",
        dest="g64_serial",
        action="store_true",
        help="controller G64 over a pty cable and the bridge (the sim's name for it; "
        "--g64-serial is the old spelling)",
    )
    parser.add_argument(
        "--no-calibrate", action="store_true", help="controller skips the limit-switch calibration"
    )
    parser.add_argument(
        "--monitor",
        type=tcp_port,
        nargs="?",
        const=MONITOR_PORT,
        default=None,
        metavar="PORT",
        help=f"serve the live web page on 127.0.0.1:PORT (default PORT {MONITOR_PORT})",
    )
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="RUN.mcap",
        help="record every message of the cell to this MCAP file (see `workcell replay`)",
    )
    parser.add_argument(
        "--ready-timeout", type=float, default=60.0, metavar="S", help="daemon start-up deadline"
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (also for the daemons)"
    )
    return parser


async def run(args: argparse.Namespace) -> dict[str, object]:
    """Run the cell until the duration ends or a signal arrives; return the report."""
    scenario = args.scenario or default_scenario()
    if not scenario.exists():
        raise FileNotFoundError(f"scenario {scenario} does not exist")
    if args.record is not None and not args.record.absolute().parent.is_dir():
        # said once here, rather than by a recorder the supervisor would restart forever
        raise FileNotFoundError(
            f"--record: directory {args.record.absolute().parent} does not exist"
        )
    tasks = scenario_tasks(scenario)
    options = CellOptions(
        scenario=scenario,
        cell=args.cell,
        port=args.port,
        serial_links=args.serial_links,
        g64_serial=args.g64_serial,
        ready_timeout_s=args.ready_timeout,
        verbose=args.verbose,
        extra={"controller": ["--no-calibrate"]} if args.no_calibrate else {},
        contacts_file=args.contacts,
        monitor_port=args.monitor,
        record_file=args.record,
    )
    cell = Cell(options, Console(markers=args.verbose > 0))
    try:
        # Signals are watched from the very start, so a SIGTERM while the daemons are still
        # starting stops them too (the Cell's exit stops whatever it had started).
        async with asyncio.TaskGroup() as tg:
            tg.create_task(wait_for_signals(), name="up.signals")
            tg.create_task(_run_cell(cell, tasks, args.duration), name="up.cell")
    except* Shutdown:
        cell.console.line("cell", "stopped")
    report = cell.report()
    if args.report:
        args.report.write_text(json.dumps(report, indent=2, default=str))
        log.info("report written to %s", args.report)
    if args.plot:
        from services.cellup.plot import plot_trace

        await asyncio.to_thread(plot_trace, cell.recorder.trace, args.plot)
        log.info("plot written to %s", args.plot)
    return report


async def _run_cell(
    cell: Cell, tasks: Sequence[tuple[float, Task]], duration_s: float | None
) -> None:
    """Start the cell, send the scenario's tasks, and stop after `duration_s` (None: never)."""
    async with cell:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(cell.run_tasks(tasks), name="up.tasks")
            if duration_s is not None:
                await asyncio.sleep(duration_s)
                raise Shutdown
            await asyncio.Event().wait()


def main(argv: list[str]) -> int:
    """Entry point of `workcell up`."""
    args = build_parser().parse_args(argv[1:])
    configure_logging(args.verbose)
    status = 0
    try:
        report = asyncio.run(run(args))
        collisions = report["collisions"]
        if collisions:
            assert isinstance(collisions, list)
            log.error(
                "the sim recorded %d collision(s): %s",
                len(collisions),
                ", ".join(f"{c.get('obstacle')} at t={c.get('t_sim_s')}" for c in collisions),
            )
            status = EXIT_COLLISION
    except* FileNotFoundError as group:
        log.error("%s", group.exceptions[0])
        status = 2
    except* TimeoutError:
        log.error("the cell did not come up within %.0f s", args.ready_timeout)
        status = 1
    return status
