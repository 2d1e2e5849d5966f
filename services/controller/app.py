"""The controller daemon: one TaskGroup owning servo loop, inbox, outbox and watchdog.

    servo     fixed-rate loop: G64 bus cycle → Supervisor.cycle → DACs (calibrating first:
              a mode of the supervisor, in the same loop)
    inbox     messages addressed to the controller → the supervisor (trajectory transfers
              through protocol.transfer.TransferReceiver: only complete, intact loci)
    world     vision's BLOCKED transfers to the planner, overheard → the supervisor's own
              locus check (docs/ARCHITECTURE.md §6a)
    outbox    the supervisor's messages → the bus (bounded; telemetry is dropped first)
    watchdog  the planner's liveliness → Supervisor.planner_alive

The arm is reached only through a `RegisterMap` (`--g64 URL`, or handed in by a test).
Every servo cycle also reads the drive watchdog's status (`protocol.g64.watchdog`): when
the board says it has tripped (it zeroed the DACs because no write came for ~3 periods:
the controller or its link was late) the controller counts the trip and re-arms at once;
the board ignores the re-arming cycle's DACs, so drive resumes only from the next cycle,
decided on a fresh reading — never on a stale command.  Trips that keep coming
(`TRIPS_TO_STOP` within `TRIP_WINDOW_S`) stop the arm (zero drive, `Supervisor.stop`), and
so do bus cycles failing for `LINK_OUTAGE_TO_STOP_S`; a shorter hiccup only costs its cycles
(the watchdog cut the drive meanwhile).  Such a stop is the link's, not the arm's: once the
link has been healthy for `RESUME_S` the arm holds where it is (`Supervisor.resume`) and the
planner re-plans its task from there; a new locus lifts it earlier.  Why not stop at
every trip: on a loaded 2-core machine a live controller misses three periods now and then,
and a stop strands the task until the planner sends a new locus.  Trips while calibrating
are treated alike (the switch edges are caught by position, at a slow approach; repeated
trips stop it, which while calibrating is a fault).  Failed bus cycles, clock overruns and
watchdog trips go out in every STATE.
Whatever ends the daemon — SIGINT/SIGTERM, cancellation, an unhandled fault — the
`finally` writes zero drive (0x80) to every DAC before the register map closes.  On
SIGINT/SIGTERM the arm is parked first when that is safe (bounded by
`safety.park_on_shutdown_s`); a second signal skips the park.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
from collections.abc import Callable
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import numpy.typing as npt

from cell.camera import CameraCalibration
from protocol.bus import Bus
from protocol.codes import Code
from protocol.errors import DecodeError, RegisterError, TransportError
from protocol.g64 import (
    ArmReading,
    EncoderUnwrapper,
    G64Arm,
    RegisterMap,
    RemoteRegisterMap,
    open_register_map,
)
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    AllClear,
    ArmMode,
    Blocked,
    EndOfFile,
    EnvironmentChanged,
    LutChange,
    Message,
    RobotEntering,
    RobotLeaving,
    StartOfFile,
    State,
    Stop,
    Trajectory,
)
from protocol.runtime import BusConfig, Shutdown, open_bus, wait_for_signals
from protocol.transfer import Locus, TransferReceiver, decode_blocked, decode_locus
from services.controller.config import ControllerConfig
from services.controller.servo import ZERO_DACS, CycleClock
from services.controller.supervisor import Supervisor, WorkArea

log = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]

INBOX_CODES: tuple[Code, ...] = (
    Code.START_OF_FILE,
    Code.TRAJECTORY,
    Code.END_OF_FILE,
    Code.ENVIRONMENT_CHANGED,
    Code.ALL_CLEAR,
    Code.LUT_CHANGE,
    Code.STOP,
)
"""What the controller listens to (docs/ARCHITECTURE.md §4)."""
WORLD_CODES: tuple[Code, ...] = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE)
"""Vision's transfers to the planner, which the controller overhears for its own check."""

SEND_TIMEOUT_S = 1.0
SHUTDOWN_TIMEOUT_S = 2.0
FIRST_READING_RETRY_S = 0.5
LINK_OUTAGE_TO_STOP_S = 0.5
"""Bus cycles failing for this long stop the arm (zero drive until a new locus).  A shorter
hiccup (a loaded machine misses a few 50 ms deadlines) only costs those cycles: the drive
watchdog has cut the drive meanwhile, and the next good reading carries on from where the
arm is."""
RESUME_S = 1.0
"""After a stop for the link (repeated trips, an outage): healthy cycles this long, and the
arm holds where it is again (the planner re-plans its task from there: no person needed)."""
TRIPS_TO_STOP = 3
TRIP_WINDOW_S = 2.0
"""This many drive watchdog trips within the window stop the arm: the link is not healthy.
An isolated trip (the board cut the drive after ~3 late periods) is re-armed at once and
the arm carries on from the fresh reading."""
"""Consecutive failed bus cycles after which the supervisor stops the arm."""


def recipient_of(msg: Message) -> str:
    """Who each outgoing message is for: entering/leaving to vision, the rest to the planner."""
    return "vision" if isinstance(msg, RobotEntering | RobotLeaving) else "planner"


@dataclass(slots=True)
class AppStats:
    """Counters of the daemon's own I/O.

    `link_failures` are failed bus cycles (STATE's `missed_cycles`); `watchdog_trips` the
    drive watchdog trips the controller saw (each latch counted once).
    """

    cycles: int = 0
    link_failures: int = 0
    watchdog_trips: int = 0
    outbox_dropped: int = 0
    send_failures: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        """Count one rejected input."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


class ControllerApp:
    """The controller daemon over one bus and one register map.

    Args:
        cfg: configuration.
        bus: the cell bus (opened by the caller).
        regmap: the arm's register map (opened by the caller).
        throttled: keep to real time (False: lock-step simulated time, for tests and benchmarks).
        work_area: the camera area test; default `CameraCalibration().work_area_contains`.
        on_cycle: called after every cycle with the supervisor (tests record joint angles with it).
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        bus: Bus,
        regmap: RegisterMap,
        *,
        throttled: bool = True,
        work_area: WorkArea | None = None,
        on_cycle: Callable[[Supervisor], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.arm = G64Arm(regmap)
        self.clock = CycleClock(cfg.servo.period_s, throttled=throttled)
        area = work_area if work_area is not None else CameraCalibration().work_area_contains
        self.outbox: asyncio.Queue[Message] = asyncio.Queue(cfg.telemetry.outbox_size)
        self.supervisor = Supervisor(cfg, area, self._emit, self.clock.now)
        self.receiver = TransferReceiver(CONTENT_TRAJECTORY)
        self.world_receiver = TransferReceiver(CONTENT_BLOCKED)
        self.unwrapper = EncoderUnwrapper()
        self.stats = AppStats()
        self.ready = asyncio.Event()
        self.parked = asyncio.Event()
        self._on_cycle = on_cycle
        self._dacs: tuple[int, int, int] = ZERO_DACS
        self._tripped = False
        self._trip_times: list[float] = []
        self._link_trouble_s = -math.inf  # the last watchdog trip or failed G64 cycle
        """The last reading's watchdog latch (a trip is acted on once, when it appears)."""

    # ------------------------------------------------------------------ run

    async def run(self, *, signals: bool = False) -> None:
        """Run until cancelled (or SIGINT/SIGTERM, with `signals`); DACs to zero on the way out."""
        try:
            async with AsyncExitStack() as stack:
                inbox = await stack.enter_async_context(
                    self.bus.subscribe(*INBOX_CODES, maxsize=1024)
                )
                world = await stack.enter_async_context(
                    self.bus.subscribe(
                        *WORLD_CODES, sender="vision", recipient="planner", maxsize=1024
                    )
                )
                await stack.enter_async_context(self.bus.announce())
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._outbox_loop(), name="controller.outbox")
                    tg.create_task(self._inbox_loop(inbox), name="controller.inbox")
                    tg.create_task(self._world_loop(world), name="controller.world")
                    tg.create_task(self._watchdog(), name="controller.watchdog")
                    tg.create_task(self._board_watch(), name="controller.board")
                    tg.create_task(self._servo_loop(), name="controller.servo")
                    if signals:
                        tg.create_task(self._signals(), name="controller.signals")
        except BaseException as err:
            if not _is_shutdown(err):
                self.supervisor.fault(repr(err))
            raise
        finally:
            await self._zero_drive()

    async def _signals(self) -> None:
        """SIGINT/SIGTERM: park (if safe, within the configured time), then end the daemon."""
        try:
            await wait_for_signals()
        except Shutdown:
            await self.park_for_shutdown()
            raise

    async def park_for_shutdown(self) -> bool:
        """Drive to park while the servo loop runs; True when the arm got there in time."""
        limit_s = self.cfg.safety.park_on_shutdown_s
        if limit_s == 0 or not self.ready.is_set() or not self.supervisor.park_for_shutdown():
            return False
        log.info("shutting down: parking first (at most %.1f s)", limit_s)
        try:
            self.parked.clear()
            async with asyncio.timeout(limit_s):
                await self.parked.wait()
        except TimeoutError:
            log.warning("shutting down: not parked within %.1f s, zeroing the drive here", limit_s)
            return False
        log.info("parked")
        return True

    async def _zero_drive(self) -> None:
        """Zero drive on every DAC; best effort, bounded in time."""
        try:
            async with asyncio.timeout(SHUTDOWN_TIMEOUT_S):
                await self.arm.write_dacs(ZERO_DACS)
            self._dacs = ZERO_DACS
            log.info("DACs at zero drive")
        except (TimeoutError, TransportError, RegisterError) as err:
            log.error("could not zero the DACs on the way out: %s", err)

    # ------------------------------------------------------------------ servo

    async def _read(self, dacs: tuple[int, int, int] | None) -> tuple[IntArray, ArmReading]:
        reading = await self.arm.cycle(dacs)
        counts = np.asarray(self.unwrapper.update(reading.counts), dtype=np.int64)
        return counts, reading

    def _watchdog_seen(self, tripped: bool) -> bool:
        """Note one reading's watchdog latch; True when a new trip appears (count it once)."""
        new = tripped and not self._tripped
        self._tripped = tripped
        if new:
            self.stats.watchdog_trips += 1
            log.error(
                "drive watchdog tripped (trip %d): the DACs were at zero drive",
                self.stats.watchdog_trips,
            )
        return new

    def _on_trip(self, now_s: float) -> None:
        """A new drive watchdog trip: go on (re-armed), unless trips keep coming."""
        self._trip_times = [t for t in self._trip_times if now_s - t < TRIP_WINDOW_S] + [now_s]
        self._link_trouble_s = now_s
        if len(self._trip_times) >= TRIPS_TO_STOP:
            self.supervisor.stop(
                f"drive watchdog tripped {len(self._trip_times)} times in {TRIP_WINDOW_S:g} s",
                resumable=True,
            )
        else:
            log.warning("drive watchdog trip: re-armed, going on from the fresh reading")

    async def _first_reading(self) -> tuple[IntArray, ArmReading]:
        """The first bus cycle, retried while the arm's server is not up yet."""
        attempts = 0
        while True:
            try:
                return await self._read(ZERO_DACS)
            except (TransportError, RegisterError) as err:
                attempts += 1
                self.stats.link_failures += 1
                if attempts == 1 or attempts % 10 == 0:
                    log.warning("arm not answering yet (%d attempts): %s", attempts, err)
                await asyncio.sleep(FIRST_READING_RETRY_S)

    async def _servo_loop(self) -> None:
        counts, first = await self._first_reading()
        if first.watchdog_tripped:
            # A latch left by the previous controller: the drive is zero already; re-arm.
            # Should this write be lost, the next reading shows the latch as a new trip.
            log.warning("drive watchdog found tripped at start: re-arming with zero drive")
            try:
                await self.arm.write_dacs(ZERO_DACS, rearm=True)
            except (TransportError, RegisterError) as err:
                self.stats.link_failures += 1
                log.warning("could not re-arm the drive watchdog: %s", err)
        self.supervisor.start(counts, first.limits)
        failures, outage_stopped, outage_since_s = 0, False, 0.0
        while True:
            if self.supervisor.mode is not ArmMode.CALIBRATING:
                self.ready.set()
            dt = await self.clock.tick()
            try:
                # Read, decide, write at once: the drive acts on this reading.  Writing it with
                # the next cycle's read instead would add a whole period of dead time, which
                # makes the phase-plane law chatter round the target on a remote (real-time) arm.
                # The read re-asserts the drive in force (zero after a failed cycle), so the
                # drive watchdog hears from a live controller twice a period and a slow reply
                # alone does not starve it.
                counts, reading = await self._read(self._dacs)
                if self._watchdog_seen(reading.watchdog_tripped):
                    self._on_trip(self.clock.now())
                dacs = self.supervisor.cycle(counts, dt, reading.limits)
                # Re-arm at once: the board ignores the re-arming cycle's DACs, so the drive
                # resumes only with the next cycle's, decided on a fresh reading.
                await self.arm.write_dacs(dacs, rearm=reading.watchdog_tripped)
            except (TransportError, RegisterError) as err:
                failures += 1
                self.stats.link_failures += 1
                now_s = self.clock.now()  # real time, or simulated time against a lock-step arm
                if failures == 1:
                    outage_since_s = now_s
                self._link_trouble_s = now_s
                log.warning("G64 cycle failed (%d in a row): %s", failures, err)
                if not outage_stopped and now_s - outage_since_s >= LINK_OUTAGE_TO_STOP_S:
                    outage_stopped = True
                    self.supervisor.stop(
                        f"G64 link failing for {now_s - outage_since_s:.2f} s: {err}",
                        resumable=True,
                    )
                self._dacs = ZERO_DACS
                continue
            failures, outage_stopped = 0, False
            self.stats.cycles += 1
            self._dacs = dacs
            if self.supervisor.resumable and self.clock.now() - self._link_trouble_s >= RESUME_S:
                self.supervisor.resume(f"the G64 link has been healthy for {RESUME_S:g} s")
            if self.supervisor.mode is ArmMode.PARKED:
                self.parked.set()
            if self._on_cycle is not None:
                self._on_cycle(self.supervisor)

    # ------------------------------------------------------------------ messages

    def _emit(self, msg: Message) -> None:
        """Queue one outgoing message without blocking; on overflow telemetry goes first.

        A STATE gets the daemon's cycle counters here (the supervisor does not own them).
        """
        if isinstance(msg, State):
            msg = dataclasses.replace(
                msg,
                missed_cycles=self.stats.link_failures,
                overruns=self.clock.overruns,
                watchdog_trips=self.stats.watchdog_trips,
            )
        if self.outbox.full():
            self.stats.outbox_dropped += 1
            if isinstance(msg, State):
                return
            log.warning("outbox full: dropping the oldest message to keep %s", msg.code.value)
            self.outbox.get_nowait()
        self.outbox.put_nowait(msg)

    async def _outbox_loop(self) -> None:
        while True:
            msg = await self.outbox.get()
            try:
                async with asyncio.timeout(SEND_TIMEOUT_S):
                    await self.bus.send(recipient_of(msg), msg)
                    if isinstance(msg, State) and "vision" in self.bus.links:
                        # On a fig 3.12 cable vision cannot overhear STATE to the planner;
                        # it needs the arm's pose to mask the arm out of the picture.
                        await self.bus.send("vision", msg)
            except (TimeoutError, TransportError) as err:
                self.stats.send_failures += 1
                log.warning("could not send %s: %s", msg.code.value, err)

    async def _inbox_loop(self, inbox: object) -> None:
        async for envelope in inbox:  # type: ignore[attr-defined]
            with self.bus.guard(envelope):
                self.handle(envelope.message, envelope.key.sender)

    async def _world_loop(self, world: object) -> None:
        async for envelope in world:  # type: ignore[attr-defined]
            with self.bus.guard(envelope):
                self.overhear(envelope.message, envelope.key.sender)

    def overhear(self, msg: Message, sender: str = "") -> None:
        """One message of vision's transfer to the planner: a complete world → the locus check.

        A broken transfer changes nothing (`TransferReceiver`); a body that does not decode
        or does not fit a joint grid is logged, counted and dropped, keeping the last world.
        """
        if not isinstance(msg, StartOfFile | Blocked | EndOfFile):
            return
        body = self.world_receiver.offer(msg, sender)
        if body is None:
            return
        if not body:
            self.supervisor.world.clear_world()
            return
        try:
            step_deg, blocked = decode_blocked(body)
            self.supervisor.world.set_blocked(step_deg, blocked)
        except (DecodeError, ValueError) as err:
            self.stats.reject("bad world")
            log.warning("world from vision dropped: %s", err)

    def handle(self, msg: Message, sender: str = "") -> None:
        """Apply one message from `sender` to the controller; bad input is logged, counted and
        ignored.  Transfers are reassembled per sender: another party's start-of-file never
        drops the planner's locus in flight."""
        sup = self.supervisor
        if isinstance(msg, StartOfFile | Trajectory | EndOfFile):
            body = self.receiver.offer(msg, sender)
            if body is None:
                return
            if not body:
                log.info("empty trajectory transfer: no path, holding")
                sup.accept_locus(Locus(path_id=0, moves=()))
                return
            try:
                locus = decode_locus(body)
            except DecodeError as err:
                self.stats.reject("bad locus")
                log.warning("trajectory refused: %s", err)
                return
            sup.accept_locus(locus)
        elif isinstance(msg, EnvironmentChanged):
            sup.environment_changed()
        elif isinstance(msg, AllClear):
            log.info("all clear from vision")
        elif isinstance(msg, LutChange):
            sup.lut_change(msg)
        elif isinstance(msg, Stop):
            sup.collision_stop(msg.reason)
        else:
            self.stats.reject(f"unexpected {msg.code.value}")
            log.warning("ignored unexpected %s", msg.code.value)

    async def _watchdog(self) -> None:
        if not self.cfg.safety.watch_planner:
            return
        async with self.bus.watch_alive("planner") as changes:
            async for alive in changes:
                log.info("planner %s", "alive" if alive else "gone")
                self.supervisor.planner_alive(alive)

    async def _board_watch(self) -> None:
        """The G64 board's party on the network (the sim, or a bridge to hardware): when its
        token goes after it was there (killed, its link lost), no cycle will be answered —
        stop at once, not after `LINK_OUTAGE_TO_STOP_S` of failed cycles; its return and
        `RESUME_S` of healthy cycles let the arm hold again.  A register map on a serial
        line has no token: the board's own drive watchdog covers it."""
        regmap = self.arm.regmap
        if not isinstance(regmap, RemoteRegisterMap):
            return
        party = regmap.server_party
        seen = False
        async with regmap.bus.watch_alive(party) as changes:
            async for alive in changes:
                if alive:
                    seen = True
                elif seen and self.supervisor.mode not in (ArmMode.STOPPED, ArmMode.FAULT):
                    self._link_trouble_s = self.clock.now()
                    self.supervisor.stop(f"the G64 board's {party} is gone", resumable=True)


def _is_shutdown(err: BaseException) -> bool:
    """A clean end: cancellation, Ctrl-C, or a Shutdown (possibly inside an exception group)."""
    if isinstance(err, BaseExceptionGroup):
        return all(_is_shutdown(e) for e in err.exceptions)
    return isinstance(err, asyncio.CancelledError | KeyboardInterrupt | Shutdown)


@dataclass(frozen=True, slots=True)
class RunOptions:
    """How the daemon reaches the cell and the arm.

    Args:
        g64_url: the register map (`protocol.g64.open_register_map`).
        bus: how to join the cell (`protocol.runtime.bus_config_from_args`); the register
            map's own transport, if a zenoh one, authenticates with the same credentials.
        throttled: real time (False: unthrottled, only sensible against a lock-step plant).
    """

    g64_url: str
    bus: BusConfig
    throttled: bool = True


async def run(cfg: ControllerConfig, options: RunOptions) -> None:
    """The daemon: open the bus and the register map, run until SIGINT/SIGTERM."""
    async with open_bus(options.bus, "controller") as bus:
        async with open_register_map(
            options.g64_url,
            cell=bus.cell,
            timeout_s=cfg.servo.g64_timeout_s,
            retries=0,
            open_link=partial(options.bus.link, "controller"),
        ) as regmap:
            app = ControllerApp(cfg, bus, regmap, throttled=options.throttled)
            try:
                await app.run(signals=True)
            except* Shutdown:
                log.info("controller stopped")
