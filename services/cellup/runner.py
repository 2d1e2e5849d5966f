"""`workcell up` as a library: router, daemons, console, scenario tasks and the report.

`Cell` owns the processes (a `ProcessSupervisor`), the operator's own bus session (the console
and the recorder listen on `workcell/<cell>/**`; TASK messages go out from it) and, when
asked, the pty "cables" of fig 3.12.  The e2e tests and `workcell bench` drive a `Cell`
directly so they can kill and restart one daemon while the rest run on.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import socket
import tempfile
import time
from collections.abc import Callable, Coroutine, Sequence
from contextlib import AbstractAsyncContextManager, AsyncExitStack
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from cell.cspace import warm_up
from protocol.bus import Bus, MessageGuard
from protocol.codec import decode
from protocol.codes import Code
from protocol.credentials import users_file
from protocol.errors import DecodeError
from protocol.keys import Key
from protocol.messages import CONTENT_BLOCKED, CONTENT_TRAJECTORY, Message, Task, TaskResult
from protocol.runtime import BusConfig, add_bus_arguments, bus_config_from_args, open_bus
from protocol.transfer import TransferReceiver, decode_blocked, decode_locus
from protocol.transport.serial import LineMonitor
from services.cellup.commands import (
    DAEMONS,
    DEFAULT_SCENARIO,
    CellCommand,
    bus_argv,
    daemon_argv,
    router_argv,
)
from services.cellup.console import Console
from services.cellup.operator import MessageTaps, Operator
from services.cellup.ptypair import PtyPair
from services.cellup.report import Recorder
from services.cellup.supervisor import ProcessSupervisor, workcell_argv
from sim.contacts import read_contacts

log = logging.getLogger(__name__)

NICENESS: dict[str, int] = {
    "vision": 5,
    "planner": 5,
    "controller": -5,
    "sim": -5,
    "router": -5,
}
"""Scheduling priority: the controller, the sim and the router between them, whose 100 Hz bus
cycle (and the drive watchdog's 30 ms behind it) must keep time on a busy machine, 5 steps
above the rest of the
machine where the system allows it (root or CAP_SYS_NICE; otherwise they run at the normal
priority, with a note); vision and the planner 5 steps below, as they work on camera frames
and re-plans, which tolerate a few ms more.  Measured on a loaded 2-core machine: the
controller missed its period hundreds of times a run, the watchdog tripped 1–3 times per
run, and (with a single trip stopping the arm) the demonstration stalled; with the
controller at the normal priority beside other engineers' test suites, a fault campaign had
10 arm stops from repeated watchdog trips in 8 runs."""

G64_BAUD = 230_400
"""The G64 cable's line rate (the inter-daemon cables keep 115,200)."""

STATE_KEY = "controller>planner:state"
"""The recorder's count of the controller's STATEs (see `Recorder.counts`)."""
WORLD_KEY = "vision>planner:end-of-file"
"""The recorder's count of vision's BLOCKED transfers to the planner (their ends)."""

LINKS: tuple[tuple[str, str], ...] = (
    ("vision", "planner"),
    ("planner", "controller"),
    ("vision", "controller"),
)
"""The three RS-232 cables of fig 3.12: every computer wired to the other two."""

_OBSERVED: tuple[Code, ...] = tuple(
    c for c in Code if c not in (Code.FRAME, Code.G64_REQUEST, Code.G64_REPLY)
)
"""What the operator decodes.  Camera frames and G64 bus cycles are left out: decoding 40 kB
frames and a thousand bus cycles a second would cost the cell a core for nothing."""


@dataclass(frozen=True, slots=True)
class CellOptions:
    """How to run the cell.

    Args:
        scenario: the sim's scenario file (its [[task]] entries go to the planner).
        cell: the `<cell>` part of every key.
        port: the embedded router's loopback port (0 = pick a free one).
        serial_links: every inter-daemon link on its own pty cable (fig 3.12).
        g64_serial: the controller's G64 over a pty cable and `workcell bridge`.
        ready_timeout_s: how long the daemons may take to announce themselves.
        verbose: -v flags passed to every daemon.
        extra: per daemon, further arguments (e.g. the controller's `--no-calibrate`).
        embedded_router: start `workcell router`; False = join the router already on `port`
            (a second cell on the same network: that router must admit this cell).
        daemons: which daemons to run (default all four).
        guest_cells: further cells the embedded router admits (each joins it with
            `embedded_router=False`); their credentials are made with the router's.
        contacts_file: where the sim keeps its own contact list (emptied at the start);
            None: a temporary file, gone with the cell.
        monitor_port: also run `workcell monitor` (the live web page) on this loopback port.
        record_file: also run `workcell record` into this MCAP file (replaced if it exists).
    """

    scenario: Path
    cell: str = "rm501"
    port: int = 0
    serial_links: bool = False
    g64_serial: bool = False
    ready_timeout_s: float = 30.0
    verbose: int = 0
    extra: dict[str, list[str]] = field(default_factory=dict)
    embedded_router: bool = True
    daemons: tuple[str, ...] = DAEMONS
    guest_cells: tuple[str, ...] = ()
    contacts_file: Path | None = None
    monitor_port: int | None = None
    record_file: Path | None = None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def operator_config(cmd: CellCommand) -> BusConfig:
    """The operator's bus settings, parsed by the daemons' own parser so they match."""
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    return bus_config_from_args(parser.parse_args(bus_argv(cmd, "operator")))


async def wait_for_port(port: int, timeout_s: float) -> None:
    """Wait until the router accepts TCP connections on 127.0.0.1:`port`."""
    async with asyncio.timeout(timeout_s):
        while True:
            try:
                _, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                await asyncio.sleep(0.05)
                continue
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
            return


class Cell:
    """The running cell.  `async with Cell(options) as cell:` starts everything; exit stops it."""

    def __init__(self, options: CellOptions, console: Console | None = None) -> None:
        self.options = options
        self.console = console or Console()
        self.recorder = Recorder()
        self.supervisor = ProcessSupervisor(self.console.line)
        self.alive: set[str] = set()
        self.port = options.port or _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        # Every party of the cell authenticates from the cell's users file, which the
        # embedded router makes on first use (mode 0600, outside the repository).
        self.command = CellCommand(
            connect=self.endpoint,
            cell=options.cell,
            scenario=str(options.scenario),
            credentials=str(users_file(options.cell)),
        )
        self.bus: Bus | None = None
        self.cables: dict[str, PtyPair] = {}
        """The open pty cables by name ("vision-planner", …, "g64"), e.g. to add line noise."""
        self.contacts_file: Path | None = None
        self.sim_up_t = 0.0
        self._stack = AsyncExitStack()
        self._tg: asyncio.TaskGroup | None = None
        self._alive_changed = asyncio.Condition()
        self._bridge_url = ""
        self.taps = MessageTaps()
        """Every observed message, for `messages` and `wait_until`."""
        self._tasks: list[asyncio.Task[None]] = []
        self._trajectories = TransferReceiver(CONTENT_TRAJECTORY)
        self._blocked = TransferReceiver(CONTENT_BLOCKED)
        self.guard = MessageGuard("operator")
        """No message stops the operator: a handler's exception is counted and logged."""

    # -- start and stop ---------------------------------------------------------------
    async def __aenter__(self) -> Cell:
        try:
            await self._start()
        except BaseException:
            await self._stack.aclose()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._stack.aclose()

    async def _start(self) -> None:
        if "vision" in self.options.daemons:
            # Vision's transform is compiled code cached on disk: compile it here, once, on
            # a machine's first run, rather than inside the daemon against its start-up.
            self.console.line(
                "cell", "loading the C-space kernel (a machine's first run compiles it, ~15 s)"
            )
            load_s = await asyncio.to_thread(warm_up)
            self.console.line("cell", f"C-space kernel ready in {load_s:.1f} s")
        # Unwound in reverse: daemons stop first (the console still watches the controller
        # park), then the sim's contact file is read, then the watchers, the operator's
        # session, the cables, the router, and the temporary contact file last.
        self.contacts_file = (
            self.options.contacts_file
            or Path(self._stack.enter_context(tempfile.TemporaryDirectory(prefix="workcell-")))
            / "contacts.jsonl"
        )
        await asyncio.to_thread(self.contacts_file.write_text, "")
        if self.options.embedded_router:
            self._stack.push_async_callback(self.supervisor.stop, "router")
            await self.start_router()
        await wait_for_port(self.port, self.options.ready_timeout_s)
        self.command = replace(await self._wire(), contacts=str(self.contacts_file))
        if self.options.monitor_port is not None:  # a listener: stops after the daemons
            self._stack.push_async_callback(self.supervisor.stop, "monitor")
            argv = ["monitor", "--port", str(self.options.monitor_port)]
            await self.supervisor.start(
                "monitor", workcell_argv(argv + bus_argv(self.command, "operator"))
            )
        if self.options.record_file is not None:  # a listener too: records the park
            self._stack.push_async_callback(self.supervisor.stop, "recorder")
            argv = ["record", "--out", str(self.options.record_file.absolute())]
            await self.supervisor.start(
                "recorder", workcell_argv(argv + bus_argv(self.command, "operator"))
            )
        self.bus = await self._stack.enter_async_context(
            open_bus(operator_config(self.command), "operator")
        )
        self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        self._stack.push_async_callback(self._cancel_tasks)
        self._stack.push_async_callback(self.reconcile_contacts)
        self._stack.push_async_callback(self._stop_daemons)
        self._spawn(self._observe(), "cellup.observe")
        for party in self.options.daemons:  # the G64 bridge is the controller: no token of its own
            self._spawn(self._watch(party), f"cellup.alive.{party}")
        self._spawn(self._status(), "cellup.status")
        for name in self.options.daemons:
            await self.start_daemon(name)
        if self.options.g64_serial:
            await self.supervisor.start("bridge", workcell_argv(self._bridge_argv()))
        await self.wait_alive(self.options.daemons, self.options.ready_timeout_s)
        if "controller" in self.options.daemons:
            # The planner needs the arm's position for a task: wait for STATEs sent after
            # every daemon was up, which the planner has heard.
            seen = self.recorder.counts.get(STATE_KEY, 0)
            await self.wait_until(
                lambda: self.recorder.counts.get(STATE_KEY, 0) >= seen + 3,
                self.options.ready_timeout_s,
            )
        if {"vision", "planner"} <= set(self.options.daemons):
            # ... and a world model from vision, without which it refuses every task.
            await self.wait_until(
                lambda: self.recorder.counts.get(WORLD_KEY, 0) >= 1, self.options.ready_timeout_s
            )
        self.console.line("cell", f"all daemons up on {self.endpoint} (cell {self.options.cell!r})")

    async def _wire(self) -> CellCommand:
        """Open the pty cables the options ask for and put their ends on the command lines."""
        links: dict[str, dict[str, str]] = {}
        extra = {
            name: ["-v"] * self.options.verbose + self.options.extra.get(name, [])
            for name in DAEMONS
        }
        cmd = replace(self.command, extra=extra)
        if self.options.serial_links:
            for left, right in LINKS:
                name = f"{left}-{right}"
                cable = await self._stack.enter_async_context(PtyPair(name, self._tap(name)))
                self.cables[name] = cable
                links.setdefault(left, {})[right] = cable.url("a")
                links.setdefault(right, {})[left] = cable.url("b")
                self.console.line("cell", f"cable {left} {cable.a_path} <-> {right} {cable.b_path}")
        g64 = None
        if self.options.g64_serial:
            cable = self.cables["g64"] = await self._stack.enter_async_context(PtyPair("g64"))
            # 230,400 baud: the servo cycle's 84 bytes take 3.6 ms of a 10 ms period
            # (protocol/PROTOCOL.md, "G64 line rate")
            g64 = cable.url("a", baud=G64_BAUD)
            self._bridge_url = cable.url("b", baud=G64_BAUD)
            self.console.line(
                "cell", f"cable controller G64 {cable.a_path} <-> bridge {cable.b_path}"
            )
        return replace(cmd, links=links, g64=g64)

    def _bridge_argv(self) -> list[str]:
        """`workcell bridge` joining the controller's G64 line to the bus as the controller."""
        return [
            "bridge",
            "--serial",
            self._bridge_url,
            "--party",
            "controller",
            "--message",
            Code.G64_REPLY.value,
            "--no-liveliness",
            *bus_argv(self.command, "bridge"),
        ]

    async def start_daemon(self, name: str) -> None:
        """Start (or restart) one daemon with its argv from the shared builder; the soft
        real-time daemons run below the servo loop and the plant it drives (`NICENESS`)."""
        await self.supervisor.start(
            name, workcell_argv(daemon_argv(self.command, name)), niceness=NICENESS.get(name, 0)
        )

    async def start_router(self) -> None:
        """Start (or restart, after a test killed it) the embedded router on the cell's port."""
        cells = (self.options.cell, *self.options.guest_cells)
        await self.supervisor.start(
            "router", workcell_argv(router_argv(self.endpoint, cells)), niceness=NICENESS["router"]
        )

    async def reconcile_contacts(self) -> int:
        """Add the contacts of the sim's own file that never arrived as SIM-EVENTs to the
        report's collisions (the cell does this once its daemons have stopped); how many."""
        if self.contacts_file is None:
            return 0
        records = await asyncio.to_thread(read_contacts, self.contacts_file)
        added = self.recorder.reconcile(records)
        if added:
            self.console.line(
                "cell", f"{added} contact(s) in the sim's contact file never came as SIM-EVENTs"
            )
        return added

    async def _stop_daemons(self) -> None:
        """The controller first, so it parks and zeroes its DACs while the sim still answers;
        then the bridge; then planner, vision and sim together."""
        children = self.supervisor.children
        codes: dict[str, int | None] = {
            n: await self.supervisor.stop(n) for n in ("controller", "bridge") if n in children
        }
        rest = [n for n in ("planner", "vision", "sim") if n in children]
        codes |= dict(
            zip(rest, await asyncio.gather(*map(self.supervisor.stop, rest)), strict=True)
        )
        self.console.line("cell", "stopped: " + ", ".join(f"{n}={c}" for n, c in codes.items()))

    async def _cancel_tasks(self) -> None:
        for task in self._tasks:
            task.cancel()

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        assert self._tg is not None
        self._tasks.append(self._tg.create_task(coro, name=name))

    # -- watching ---------------------------------------------------------------------
    async def _watch(self, party: str) -> None:
        assert self.bus is not None
        async with self.bus.watch_alive(party) as states:
            async for up in states:
                async with self._alive_changed:
                    (self.alive.add if up else self.alive.discard)(party)
                    self._alive_changed.notify_all()
                if up and party == "sim" and not self.sim_up_t:
                    self.sim_up_t = time.time()  # the scenario's clock starts with the sim
                self.console.line("cell", f"{party} is {'UP' if up else 'DOWN'}")

    async def wait_alive(self, parties: Sequence[str], timeout_s: float, up: bool = True) -> None:
        """Wait until every party in `parties` is (or, with up=False, is no longer) alive."""
        async with asyncio.timeout(timeout_s), self._alive_changed:
            await self._alive_changed.wait_for(
                lambda: all((p in self.alive) == up for p in parties)
            )

    async def _observe(self) -> None:
        """Decode every message of the cell for the console, the recorder and waiters."""
        assert self.bus is not None
        async with self.bus.subscribe(
            *_OBSERVED, sender="*", recipient="*", maxsize=8192
        ) as envelopes:
            async for envelope in envelopes:
                self._on_message(envelope.key, envelope.message)

    def _on_message(self, key: Key, msg: Message) -> None:
        """One message seen on the network or tapped off a cable."""
        with self.guard(key):
            self.console.event(key, msg)
            self.recorder.offer(key, msg, time.time())
            if key.code in (Code.START_OF_FILE, Code.TRAJECTORY, Code.BLOCKED, Code.END_OF_FILE):
                if key.sender == "planner" and key.recipient == "controller":
                    body = self._trajectories.offer(msg, key.sender)
                    if body is not None:
                        self._on_locus(body)
                elif key.sender == "vision" and key.recipient == "planner":
                    body = self._blocked.offer(msg, key.sender)
                    if body is not None:
                        self._on_blocked(body)
        with self.guard(key):
            self.taps.offer(key.code, msg)

    def _tap(self, cable: str) -> Callable[[str, bytes], None]:
        """A line monitor for one cable: decode the frames going each way, as `_observe` does."""
        monitor = LineMonitor()

        def tap(way: str, data: bytes) -> None:
            for message in monitor.feed(way, data):
                try:
                    self._on_message(
                        message.key, decode(message.payload, expected=message.key.code)
                    )
                except DecodeError as err:  # the daemons' own receivers count and drop it too
                    log.debug("%s: undecodable message on the line: %s", cable, err)

        return tap

    def _on_locus(self, body: bytes) -> None:
        if not body:
            self.console.line("cell", "planner sent an empty trajectory locus")
            return
        locus = decode_locus(body)
        goal = locus.moves[-1].q_deg if locus.moves else None
        if goal is not None:
            path = [tuple(m.q_deg) for m in locus.moves]
            self.recorder.locus(locus.path_id, path, time.time())  # type: ignore[arg-type]
        self.console.line(
            "cell",
            f"new trajectory locus path {locus.path_id} (task {locus.task_id}): "
            f"{len(locus.moves)} moves → {goal}",
        )

    def _on_blocked(self, body: bytes) -> None:
        if not body:
            self.console.line("cell", "vision: no obstacles (start-of-file, end-of-file)")
            return
        step_deg, units = decode_blocked(body)
        self.console.line(
            "cell", f"vision: {int(units.sum())} of {units.size} units BLOCKED at {step_deg:g}°"
        )

    async def _status(self) -> None:
        while True:
            await asyncio.sleep(self.console.status_period_s)
            rec = self.recorder
            self.console.status(
                self.alive,
                f"controller {rec.controller_mode or '?'}"
                f" path {rec.controller_path_id}"
                f" | re-plans {len(rec.replans)} | collisions {len(rec.collisions)}",
            )

    def messages(
        self, *codes: Code, maxsize: int = 1024
    ) -> AbstractAsyncContextManager[asyncio.Queue[Message]]:
        """A queue of every observed message with one of `codes` while the context is open."""
        return self.taps.messages(*codes, maxsize=maxsize)

    async def wait_until(self, check: Callable[[], bool], timeout_s: float) -> None:
        """Wait until `check()` holds, re-checked on every message; TimeoutError at `timeout_s`."""
        await self.taps.wait_until(check, timeout_s)

    # -- tasks --------------------------------------------------------------------------
    @property
    def controller_mode(self) -> str:
        """The mode of the controller's last STATE ("" before the first): `Feed`'s."""
        return self.recorder.controller_mode

    @property
    def operator(self) -> Operator:
        """The operator of this cell (services/cellup/operator.py), on the cell's session."""
        assert self.bus is not None, "the cell is not running"
        return Operator(self.bus, self, lambda text: self.console.line("cell", text))

    async def send_task(self, task: Task) -> None:
        """Send one TASK to the planner."""
        await self.operator.send_task(task)

    async def request_task(
        self, task: Task, reply_timeout_s: float = 2.0, attempts: int = 5
    ) -> TaskResult:
        """Send TASK until the planner answers with its TASK-RESULT (`Operator.request_task`)."""
        return await self.operator.request_task(task, reply_timeout_s, attempts)

    async def run_tasks(
        self, tasks: Sequence[tuple[float, Task]], ready_timeout_s: float = 120.0
    ) -> None:
        """Send each (at_s, task) at `at_s` seconds of the scenario (from the sim's start),
        but not before the controller has calibrated (`Operator.run_tasks`)."""
        await self.operator.run_tasks(tasks, self.sim_up_t, ready_timeout_s)

    def kill(self, name: str, sig: int = signal.SIGKILL, *, restart: bool = True) -> None:
        """Signal one daemon's process group (the kill tests).

        Args:
            restart: True: if it dies, the supervisor restarts it with back-off, as after a
                crash; False: it stays down until `start_daemon` / `start_router`.
        """
        self.supervisor.signal(name, sig, restart=restart)

    def report(self) -> dict[str, Any]:
        """The recorder's report plus the processes' exit statuses."""
        data = self.recorder.report()
        children = self.supervisor.children
        data["exits"] = {name: child.exits for name, child in children.items()}
        data["restarts"] = {
            name: [asdict(r) for r in child.restarts] for name, child in children.items()
        }
        data["contact_file"] = str(self.contacts_file) if self.contacts_file else None
        data["operator_handler_errors"] = dict(self.guard.failures)
        data["endpoint"] = self.endpoint
        data["cell"] = self.options.cell
        data["scenario"] = str(self.options.scenario)
        return data


def default_scenario() -> Path:
    """The §6.6 demonstration shipped in scenarios/ (by sim-camera)."""
    return Path(__file__).resolve().parents[2] / "scenarios" / DEFAULT_SCENARIO
