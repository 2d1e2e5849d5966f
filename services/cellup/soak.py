"""`workcell soak`: the fault campaign — random runs of the whole cell, faults injected, judged
against the sim's ground truth.

    workcell soak --runs N --seed S [--faults LIST] [--report FILE.json] [--duration S]
                  [--faults-per-run K] [-v]

Each run (seed S + i) is drawn by `services.cellup.soakgen.generate_run`: obstacles of vision's
template kinds put down, moved and taken away, random reachable tasks, and 1–3 faults (or
`--faults-per-run`) at random times.  The run's scenario goes to a temporary TOML file and the
cell runs it (`Cell(CellOptions(scenario=…, extra={"controller": ["--no-calibrate"]}))`, with
the serial cables of fig 3.12 when a serial-noise fault is drawn) for `--duration` seconds of
scenario time.  `services.cellup.soakreport` judges what was seen; the report is JSON
(`--report`) and a table on the console.

How each fault is injected — the least invasive seam for each; no daemon is changed:

- kill-planner, -vision, -sim, -controller: SIGKILL to the daemon's process group; the
  campaign restarts it with the same command line `down_s` (0.5–3 s) after it died;
- kill-router: the same for the embedded `workcell router` (same port; clients reconnect);
- g64-drop: SIGSTOP of the sim's process group for `pause_ms` (100–300 ms), then SIGCONT:
  the register map answers nothing meanwhile, as a G64 board that stops answering (the
  sim's camera and physics pause too; the physics catches up afterwards);
- g64-delay: the sim stopped for `pause_ms` (15–40 ms) out of every 100 ms for `window_s`
  (1–3 s): replies come late by up to the pause, around the controller's 50 ms deadline;
- cpu-load: one busy process per core (`python -c "while True: pass"`) for `window_s` (2–6 s);
- serial-noise: the run's inter-daemon links on pty cables (fig 3.12); each relayed bit
  flipped with probability `bit_error_rate` (1e-3–1e-2) for `window_s` (1–4 s).

When a fault is over, the campaign sends that fault's recovery task (a goal drawn with the
run) and repeats it every `RECOVERY_RETRY_S` until the planner accepts it or the next fault
is due: `recovered_s` needs work to take up, and without it a cell that stopped at one fault
would meet every later fault already stopped.

What the campaign watches besides the bus: the daemons' output lines (through the `Cell`'s
console: vision's picture, the controller's hold/stop lines) and, every 20 ms, the sim's DAC
registers read by the campaign itself as a G64 client (reads only, no writes), the drive-side
truth when the controller is dead.  Its G64 client's own timeout warnings (while the sim is
dead or stopped) are silenced.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from protocol.bus import Bus
from protocol.codes import Code
from protocol.errors import WorkcellError
from protocol.g64 import RemoteRegisterMap
from protocol.g64.registers import DAC_ADDRESSES
from protocol.messages import Task
from protocol.runtime import configure_logging, open_bus
from services.cellup.console import Console
from services.cellup.runner import Cell, CellOptions, operator_config
from services.cellup.soakgen import FAULT_KINDS, KILL_TARGETS, Fault, RunPlan, generate_run
from services.cellup.soakreport import (
    PROBE_PERIOD_S,
    FaultRecord,
    SoakObserver,
    format_table,
    totals,
)
from services.cellup.supervisor import busy_cores
from sim.scenario import load_scenario

log = logging.getLogger(__name__)

OBSERVED: tuple[Code, ...] = (
    Code.STATE,
    Code.STOP,
    Code.COLLISION,
    Code.SIM_EVENT,
    Code.TASK_RESULT,
)
G64_DELAY_PERIOD_S = 0.1
"""g64-delay: one pause of the sim every this often."""
RESTART_TIMEOUT_S = 30.0
RECOVERY_TASK_ID = 1000
"""Recovery tasks are numbered from here (the scenario's own tasks from 1)."""
RECOVERY_RETRY_S = 1.0


class SoakConsole(Console):
    """The cell's console, with every line also handed to the observer; echoed when verbose."""

    def __init__(
        self, sink: Callable[[str, str, float], None], echo: bool, out: TextIO | None = None
    ) -> None:
        super().__init__(out)
        self._line_sink = sink
        self.echo = echo

    def line(self, source: str, text: str) -> None:
        """Hand the line to the observer (with the time it was read); print it if verbose."""
        self._line_sink(source, text, time.time())
        if self.echo:
            super().line(source, text)


async def _pump(queue: asyncio.Queue[Any], observer: SoakObserver) -> None:
    """Hand the observed messages to the observer as they come."""
    while True:
        msg = await queue.get()
        observer.offer(msg, time.time())


async def _probe(cell: Cell, observer: SoakObserver) -> None:
    """Read the sim's DACs every PROBE_PERIOD_S (reads only: the drive is never touched).

    The router admits G64 requests only from the controller, so the probe reads with the
    controller's credentials from the cell's users file (a harness of the cell's owner, on
    its own session; the controller ignores replies to req_ids it did not send)."""
    async with open_bus(operator_config(cell.command), "controller") as bus:
        await _probe_with(bus, cell, observer)


async def _probe_with(bus: Bus, cell: Cell, observer: SoakObserver) -> None:
    regmap = RemoteRegisterMap(
        bus, cell.options.cell, "sim", timeout_s=2 * PROBE_PERIOD_S, retries=0
    )
    try:
        while True:
            started = time.monotonic()
            sent_t = time.time()
            try:
                dacs = await regmap.read(DAC_ADDRESSES)
                observer.probe(sent_t, time.time(), tuple(dacs))
            except WorkcellError:  # the sim dead or stopped, the router gone: no reading
                pass
            await asyncio.sleep(max(0.0, PROBE_PERIOD_S - (time.monotonic() - started)))
    finally:
        await regmap.close()


async def _request(cell: Cell, task: Task, attempts: int = 3) -> bool:
    """Send `task` until the planner answers; whether it accepted (False: refused or silent)."""
    try:
        result = await cell.request_task(task, reply_timeout_s=1.0, attempts=attempts)
    except TimeoutError:
        cell.console.line("soak", f"task {task.task_id}: no answer from the planner")
        return False
    return result.ok


async def _send_tasks(
    cell: Cell, t0: float, tasks: Sequence[tuple[float, Task]], sent: list[tuple[float, Task]]
) -> None:
    """Each task at its time; a task the planner does not answer (it may be dead) is skipped."""
    for at_s, task in tasks:
        await asyncio.sleep(max(0.0, t0 + at_s - time.time()))
        sent.append((time.time(), task))
        await _request(cell, task)


async def _recover(cell: Cell, task: Task, until_t: float, sent: list[tuple[float, Task]]) -> None:
    """Offer `task` every RECOVERY_RETRY_S until the planner accepts it or `until_t`."""
    sent.append((time.time(), task))
    while time.time() < until_t:
        started = time.monotonic()
        if await _request(cell, task, attempts=1):
            return
        await asyncio.sleep(max(0.0, RECOVERY_RETRY_S - (time.monotonic() - started)))


async def _restart(cell: Cell, name: str, down_s: float) -> None:
    """SIGKILL `name`'s process group, wait for it to die, then start it again after down_s
    (the cell's own supervisor is told not to restart it: the campaign does, on its time)."""
    cell.kill(name, signal.SIGKILL, restart=False)
    await cell.supervisor.wait(name, RESTART_TIMEOUT_S)
    await asyncio.sleep(down_s)
    if name == "router":
        await cell.start_router()
    else:
        await cell.start_daemon(name)


async def _pause_sim(cell: Cell, pause_s: float) -> None:
    """Stop the sim's whole process group for `pause_s`; it always gets SIGCONT."""
    cell.supervisor.signal("sim", signal.SIGSTOP)
    try:
        await asyncio.sleep(pause_s)
    finally:
        cell.supervisor.signal("sim", signal.SIGCONT)


async def _cpu_load(window_s: float) -> None:
    """One busy process per core for `window_s`."""
    async with busy_cores():
        await asyncio.sleep(window_s)


async def _serial_noise(cell: Cell, window_s: float, bit_error_rate: float) -> None:
    """Flip bits on every inter-daemon cable for `window_s`."""
    for cable in cell.cables.values():
        cable.bit_error_rate = bit_error_rate
    try:
        await asyncio.sleep(window_s)
    finally:
        for cable in cell.cables.values():
            cable.bit_error_rate = 0.0


async def inject(cell: Cell, fault: Fault) -> None:
    """Do `fault` to the running cell and return when it is over (restarted, resumed, gone)."""
    if fault.kind in KILL_TARGETS:
        await _restart(cell, KILL_TARGETS[fault.kind], fault.down_s)
    elif fault.kind == "g64-drop":
        await _pause_sim(cell, fault.pause_ms / 1e3)
    elif fault.kind == "g64-delay":
        end = time.monotonic() + fault.window_s
        while time.monotonic() < end:
            await _pause_sim(cell, fault.pause_ms / 1e3)
            await asyncio.sleep(max(0.0, G64_DELAY_PERIOD_S - fault.pause_ms / 1e3))
    elif fault.kind == "cpu-load":
        await _cpu_load(fault.window_s)
    elif fault.kind == "serial-noise":
        await _serial_noise(cell, fault.window_s, fault.bit_error_rate)
    else:
        raise ValueError(f"unknown fault {fault.kind!r}")


async def _inject_all(
    cell: Cell, t0: float, plan: RunPlan, observer: SoakObserver, sent: list[tuple[float, Task]]
) -> None:
    """Each fault at its time, then its recovery task until the next fault is due."""
    due = [t0 + f.t_s for f in plan.faults[1:]] + [t0 + plan.duration_s]
    for i, (fault, goal, next_t) in enumerate(
        zip(plan.faults, plan.recovery_goals, due, strict=True)
    ):
        await asyncio.sleep(max(0.0, t0 + fault.t_s - time.time()))
        cell.console.line("soak", f"fault {fault.kind} {fault.as_dict()}")
        started = time.time()
        params = fault.as_dict()
        try:
            await inject(cell, fault)
        except (OSError, RuntimeError, TimeoutError) as err:  # the run goes on; the report says so
            log.error("fault %s could not be injected or undone: %s", fault.kind, err)
            params["error"] = repr(err)
        observer.fault(FaultRecord(fault.kind, started, time.time(), params))
        await _recover(cell, Task(RECOVERY_TASK_ID + i, goal), next_t, sent)


async def run_plan(plan: RunPlan, workdir: Path, *, verbose: bool = False) -> dict[str, Any]:
    """Run one plan on a fresh cell and return its report entry."""
    scenario = workdir / f"soak-{plan.seed}.toml"
    scenario.write_text(plan.scenario_toml(), encoding="utf-8")
    parsed = load_scenario(scenario)  # the sim's own parser checks the file too
    tasks = parsed.task_messages
    observer = SoakObserver(parsed)
    options = CellOptions(
        scenario=scenario,
        cell=f"soak{plan.seed}",
        serial_links=plan.serial_links,
        ready_timeout_s=60.0,
        extra={"controller": ["--no-calibrate"]},
    )
    cell = Cell(options, SoakConsole(observer.line, echo=verbose))
    sent: list[tuple[float, Task]] = []
    t0 = end_t = 0.0
    # Subscribed before the cell starts, so the sim's first SIM-EVENTs (the obstacles
    # standing at t = 0) are seen too.
    async with cell.messages(*OBSERVED, maxsize=65536) as queue, asyncio.TaskGroup() as tg:
        pump = tg.create_task(_pump(queue, observer), name="soak.pump")
        try:
            async with cell:
                t0 = cell.sim_up_t
                async with asyncio.TaskGroup() as run:
                    probe = run.create_task(_probe(cell, observer), name="soak.probe")
                    sender = run.create_task(_send_tasks(cell, t0, tasks, sent), name="soak.tasks")
                    faults = run.create_task(
                        _inject_all(cell, t0, plan, observer, sent), name="soak.faults"
                    )
                    await asyncio.sleep(max(0.0, t0 + plan.duration_s - time.time()))
                    await faults  # a fault still under way at the end is seen through
                    end_t = time.time()
                    probe.cancel()  # a task cancelled from outside ends the group quietly
                    sender.cancel()
        finally:
            await asyncio.sleep(0)  # let the pump take what the cell's exit left queued
            while not queue.empty():
                observer.offer(queue.get_nowait(), time.time())
            pump.cancel()
    # The Cell reconciled the sim's contact file on its way out: contacts whose SIM-EVENT
    # was lost (the router down, a sim killed before it sent) are in its recorder now.
    observer.contacts_from_file(
        [c for c in cell.recorder.collisions if c.get("source") == "contact-file"]
    )
    report = observer.report(plan.seed, t0, end_t or time.time(), sent)
    report["exits"] = {n: c.exits for n, c in cell.supervisor.children.items()}
    report["serial_links"] = plan.serial_links
    report["bits_flipped"] = sum(c.bits_flipped for c in cell.cables.values())
    return report


async def campaign(
    runs: int,
    seed: int,
    faults: Sequence[str] = FAULT_KINDS,
    duration_s: float = 30.0,
    faults_per_run: int | None = None,
    *,
    verbose: bool = False,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """`runs` runs with seeds seed, seed + 1, …; the whole report."""
    plans = [generate_run(seed + i, faults, duration_s, faults_per_run) for i in range(runs)]
    results = []
    with tempfile.TemporaryDirectory(prefix="workcell-soak-") as tmp:
        for i, plan in enumerate(plans):
            kinds = ", ".join(f"{f.kind}@{f.t_s:g}s" for f in plan.faults) or "none"
            say(
                f"run {i + 1}/{runs} seed {plan.seed}: {len(plan.placements)} obstacle(s), "
                f"{len(plan.tasks)} task(s), faults {kinds}"
            )
            results.append(await run_plan(plan, Path(tmp), verbose=verbose))
    return {
        "seed": seed,
        "duration_s": duration_s,
        "fault_kinds": list(faults),
        "runs": results,
        "totals": totals(results),
    }


def build_parser() -> argparse.ArgumentParser:
    """The `workcell soak` options."""
    parser = argparse.ArgumentParser(prog="workcell soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=_positive, default=5, help="how many runs (default 5)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the first run (default 1)")
    parser.add_argument(
        "--faults",
        default=",".join(FAULT_KINDS),
        help=f"comma-separated fault kinds to draw from (default all: {','.join(FAULT_KINDS)})",
    )
    parser.add_argument(
        "--faults-per-run",
        type=_positive,
        default=None,
        metavar="K",
        help="faults per run (default 1–3)",
    )
    parser.add_argument(
        "--duration", type=float, default=30.0, metavar="S", help="cell time per run (default 30)"
    )
    parser.add_argument("--report", type=Path, default=None, help="write the JSON report here")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="show the cell's console"
    )
    return parser


def _positive(text: str) -> int:
    """An argparse type: an integer ≥ 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def main(argv: list[str]) -> int:
    """Entry point of `workcell soak`."""
    args = build_parser().parse_args(argv[1:])
    configure_logging(args.verbose - 1)
    # The DAC probe's client warns of every unanswered read, the cell of every unanswered
    # TASK: a dead sim or planner is the point here (the report counts what matters).
    logging.getLogger("protocol.g64.remote").setLevel(logging.ERROR)
    if not args.verbose:
        logging.getLogger("services.cellup.runner").setLevel(logging.ERROR)
    faults = [f.strip() for f in args.faults.split(",") if f.strip()]
    try:
        report = asyncio.run(
            campaign(
                args.runs,
                args.seed,
                faults,
                args.duration,
                args.faults_per_run,
                verbose=args.verbose > 0,
            )
        )
    except ValueError as err:
        log.error("%s", err)
        return 2
    print(format_table(report))
    if args.report:
        args.report.write_text(json.dumps(report, indent=2, default=str), encoding="utf-8")
        print(f"report written to {args.report}")
    return 0
