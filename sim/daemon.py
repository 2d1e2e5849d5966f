"""`workcell sim`: the world as the daemons see it — plant, bench timeline, camera, G64 map.

Two layers:

* `SimWorld` (synchronous, no I/O): steps the plant at `rate_hz` with collision truth
  attached (`sim.truth.CollisionTruth`, checked by the plant after every physics step)
  and the drive watchdog checked after every physics step too (`sim.registers`: zero
  drive when no DAC write came for `watchdog_s` of simulated time), applies the scenario
  timeline at the step it falls in, and returns what the outside world should hear:
  camera frames due (at the scenario's fps, in simulated time), motor-current batches
  and ground-truth events (a watchdog trip is SIM-EVENT "watchdog-tripped").  Everything
  is a function of the scenario, the seed and the DAC inputs, so a run is deterministic
  for a seed.
* `run(cfg)` (asyncio): one TaskGroup with the physics pacer (real time, ``--speed X``
  times real time, or lock-step, where each controller bus cycle that reads an encoder
  advances the world by one servo period), the publisher (renders frames off the loop
  with `asyncio.to_thread` and sends FRAME → vision, MOTOR-CURRENTS → planner,
  SIM-EVENT → operator), the G64 register-map server, and the optional serial G64
  bridge on a pseudo-terminal (`sim.serial_bridge`; its device path is printed alone on a
  stdout line for the controller's `--g64 serial://PATH`).  SIGINT/SIGTERM stop it
  cleanly (`protocol.runtime`).  With `--contacts FILE` every contact is also appended to
  FILE as it begins, before the physics steps on (`sim.contacts`): the ground truth
  survives a lost SIM-EVENT and a `kill -9`.

Timestamps: in real-time mode a message's `t` is `time.time()` when the physics reached
that instant (a frame's capture time); in the other modes it is the start's wall time
plus simulated time, so downstream clocks follow the simulation.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.collision import clearance_mm
from cell.obstacles import Obstacle
from protocol.bus import Bus
from protocol.errors import TransportError
from protocol.g64 import serve_register_map
from protocol.g64.registers import ENCODER_ADDRESSES, READABLE
from protocol.g64.watchdog import DEFAULT_WATCHDOG_S, DriveWatchdog
from protocol.messages import Frame, Message, MotorCurrents, SimEvent
from protocol.runtime import BusConfig, Shutdown, open_bus, wait_for_signals
from sim.camera import Camera
from sim.contacts import ContactFile
from sim.plant import Plant
from sim.registers import PlantRegisterMap, WatchdogTrip, enforce_watchdog
from sim.scenario import ObstacleEvent, Scenario, obstacle_detail, obstacle_name
from sim.serial_bridge import SerialBridge
from sim.truth import CollisionTruth, Contact

log = logging.getLogger(__name__)

MOTION_UPDATE_S = 0.01
"""While an obstacle glides, collision truth gets its new position this often (sim time)."""

LAG_LIMIT_S = 1.0
"""Real time: if physics falls this far behind the clock it resumes the pace from there."""
LAG_WARNING_PERIOD_S = 10.0
"""At most one lag warning per this many wall seconds."""

_ENCODERS = frozenset(a for pair in ENCODER_ADDRESSES for a in pair)


@dataclass(frozen=True, slots=True)
class FrameJob:
    """A frame to render: the bench and the arm at one simulated instant."""

    seq: int
    t_sim_s: float
    obstacles: tuple[Obstacle, ...]
    q_deg: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class CurrentsBatch:
    """Motor currents sampled every physics step since `t0_sim_s` (A, rows = samples), and
    the drive in force at each (the DAC registers, read back with the currents)."""

    t0_sim_s: float
    samples: tuple[tuple[float, float, float], ...]
    dacs: tuple[tuple[int, int, int], ...]


@dataclass(frozen=True, slots=True)
class WorldEvent:
    """Ground truth for the operator: a timeline step or a collision."""

    t_sim_s: float
    kind: str
    detail: dict[str, object]


Output = FrameJob | CurrentsBatch | WorldEvent


def timeline_event(ev: ObstacleEvent) -> WorldEvent:
    """The SIM-EVENT for one timeline step, with the obstacle's parameters."""
    kind = {"add": "obstacle-added", "move": "obstacle-moved", "remove": "obstacle-removed"}[
        ev.action
    ]
    detail: dict[str, object] = {
        "name": ev.name,
        "t_sim_s": ev.t_s,
        "obstacle": obstacle_detail(ev.obstacle),
    }
    if ev.action == "move":
        detail |= {"by_mm": list(ev.by_mm), "duration_s": ev.duration_s}
    return WorldEvent(ev.t_s, kind, detail)


def contact_event(contact: Contact) -> WorldEvent:
    """The SIM-EVENT for the start of one contact between the arm and an obstacle or the bench."""
    return WorldEvent(
        contact.t_s,
        "collision",
        {
            "obstacle": contact.obstacle,
            "q_deg": list(contact.q_deg),
            "depth_mm": contact.depth_mm,
            "t_sim_s": contact.t_s,
        },
    )


def watchdog_event(trip: WatchdogTrip) -> WorldEvent:
    """The SIM-EVENT for a drive watchdog trip: when, and the drive it zeroed."""
    return WorldEvent(
        trip.t_s,
        "watchdog-tripped",
        {"t_sim_s": trip.t_s, "dacs": list(trip.dacs), "zeroed": list(trip.zeroed)},
    )


class SimWorld:
    """Plant + timeline + collision truth + drive watchdog + camera and current schedules.

    Args:
        scenario: what happens on the bench.
        rate_hz: physics steps per simulated second (the plant sub-steps further if needed).
        currents_per_batch: samples per MOTOR-CURRENTS message (50 at 1 kHz = 20 messages/s).
        watchdog_s: the drive watchdog's timeout in simulated seconds (`protocol.g64.watchdog`).

    An obstacle the timeline adds is put down only where the physical arm is at least the
    scenario's `place_clearance_mm` from it; until then it is *held* off the bench, as a
    person waits for the arm to pass before putting a can down (a timeline cannot know
    where the arm will be).  Its SIM-EVENT "obstacle-added" comes when it is really put
    down, where the timeline has it then; a removal while it is held cancels it.  Moves
    are not held: pushing an obstacle into the arm is a collision the sim must record.
    """

    def __init__(
        self,
        scenario: Scenario,
        rate_hz: float = 1000.0,
        currents_per_batch: int = 50,
        watchdog_s: float = DEFAULT_WATCHDOG_S,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if currents_per_batch < 1:
            raise ValueError(f"currents_per_batch must be >= 1, got {currents_per_batch}")
        self.held: dict[str, ObstacleEvent] = {}
        """Added obstacles waiting for the arm to move away, by name."""
        self.scenario = scenario
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.currents_per_batch = currents_per_batch
        self.truth = CollisionTruth(scenario.obstacles_at(0.0))
        self.plant = Plant(scenario.plant, seed=scenario.seed, truth=self.truth)
        self.watchdog = DriveWatchdog(watchdog_s)
        self.obstacles: tuple[Obstacle, ...] = self.truth.obstacles
        self.steps = 0
        self.frames = 0
        self._frame_period_s = 1.0 / scenario.camera.fps
        self._next_frame_s = 0.0
        self._contacts_seen = 0
        self._last_motion_update_s = -math.inf
        self._currents: list[tuple[float, float, float]] = []
        self._drives: list[tuple[int, int, int]] = []
        self._currents_t0_s = 0.0

    @property
    def t_s(self) -> float:
        """Simulated time: the plant's clock."""
        return self.plant.t_s

    def start(self) -> list[Output]:
        """What is true before the first step: the initial obstacles and the first frame."""
        out: list[Output] = [
            WorldEvent(
                0.0,
                "obstacle-added",
                {"name": obstacle_name(o, i), "t_sim_s": 0.0, "obstacle": obstacle_detail(o)},
            )
            for i, o in enumerate(self.obstacles)
        ]
        out += self._frame_if_due()
        return out

    def _frame_if_due(self) -> list[Output]:
        if self.t_s + 1e-9 < self._next_frame_s:
            return []
        self._next_frame_s += self._frame_period_s
        self.frames += 1
        # A gliding obstacle is drawn where it is now, not where truth last updated it.
        bench = self._bench_at(self.t_s) if self.scenario.moving_at(self.t_s) else self.obstacles
        return [FrameJob(self.frames, self.t_s, bench, self.plant.q_deg)]

    def _bench_at(self, t_s: float) -> tuple[Obstacle, ...]:
        """The timeline's bench at `t_s` less the obstacles held off it."""
        return tuple(o for n, o in self.scenario.bench_at(t_s).items() if n not in self.held)

    def _too_close(self, obstacle: Obstacle) -> bool:
        """Whether the physical arm, where it is now, is within the placing clearance."""
        q = np.asarray(self.plant.q_deg, dtype=np.float64).reshape(1, 3)
        return (
            float(clearance_mm(q, [obstacle], self.truth.model)[0])
            < self.scenario.place_clearance_mm
        )

    def _hold_or_release(self, started: Sequence[ObstacleEvent], t_s: float) -> list[Output]:
        """Hold new obstacles that would land on the arm; put held ones down once it is clear.

        Returns the SIM-EVENTs of the events that really happen: `started` less the held
        additions (and the moves and removals of held obstacles), plus the releases.
        """
        announced: list[Output] = []
        for ev in started:
            if ev.action == "add" and self._too_close(ev.obstacle):
                self.held[ev.name] = ev
                log.info("t=%.3f s: %s held: the arm is in the way", t_s, ev.name)
            elif ev.name in self.held:
                if ev.action == "remove":
                    del self.held[ev.name]
                    log.info("t=%.3f s: %s, still held, is not put down", t_s, ev.name)
            else:
                log.info("t=%.3f s: %s %s", ev.t_s, ev.action, ev.name)
                announced.append(timeline_event(ev))
        if self.held:
            now = self.scenario.bench_at(t_s)
            for name in [n for n in self.held if not self._too_close(now[n])]:
                del self.held[name]
                log.info("t=%.3f s: %s put down, the arm is clear", t_s, name)
                announced.append(
                    WorldEvent(
                        t_s,
                        "obstacle-added",
                        {"name": name, "t_sim_s": t_s, "obstacle": obstacle_detail(now[name])},
                    )
                )
        return announced

    def _apply_timeline(self, t0_s: float, t1_s: float) -> list[Output]:
        """Bring the bench (and collision truth) up to t1_s; announce the events in (t0_s, t1_s]."""
        started = self.scenario.events_between(t0_s, t1_s)
        was_held = set(self.held)
        announced = self._hold_or_release(started, t1_s) if started or self.held else []
        gliding = self.scenario.moving_at(t1_s)
        finished = any(
            ev.action == "move" and t0_s < ev.end_s <= t1_s for ev in self.scenario.events
        )
        due = gliding and t1_s - self._last_motion_update_s >= MOTION_UPDATE_S
        if started or finished or due or set(self.held) != was_held:
            self.obstacles = self._bench_at(t1_s)
            self.truth.set_obstacles(self.obstacles)
            self._last_motion_update_s = t1_s
        return announced

    def advance(self, dt_s: float) -> list[Output]:
        """Step the world by `dt_s` (a whole number of physics steps, at least one)."""
        n = max(1, round(dt_s * self.rate_hz))
        out: list[Output] = []
        for _ in range(n):
            t0 = self.t_s
            self.plant.step(self.dt_s)
            self.steps += 1
            trip = enforce_watchdog(self.watchdog, self.plant)
            if trip is not None:
                out.append(watchdog_event(trip))
            out += self._apply_timeline(t0, self.t_s)
            contacts = self.truth.contacts
            if len(contacts) > self._contacts_seen:
                out += [contact_event(c) for c in contacts[self._contacts_seen :]]
                self._contacts_seen = len(contacts)
            if not self._currents:
                self._currents_t0_s = self.t_s
            self._currents.append(self.plant.currents_a)
            self._drives.append(self.plant.dacs)
            if len(self._currents) >= self.currents_per_batch:
                out.append(
                    CurrentsBatch(self._currents_t0_s, tuple(self._currents), tuple(self._drives))
                )
                self._currents, self._drives = [], []
            out += self._frame_if_due()
        return out


class WorldRegisterMap(PlantRegisterMap):
    """The plant's register map; in lock-step each encoder-reading cycle advances the whole world.

    `PlantRegisterMap`'s own lock-step advances only the plant; here the timeline, the
    camera schedule and the current batches move with it, and their outputs are handed
    to `offer` (which must not block: it runs inside the bus cycle).
    """

    def __init__(
        self,
        world: SimWorld,
        lockstep_dt_s: float | None,
        offer: OutputSink,
        stop_at_s: float | None = None,
    ) -> None:
        super().__init__(world.plant, watchdog=world.watchdog)
        self.world = world
        self.step_s = lockstep_dt_s
        self.offer = offer
        self.stop_at_s = stop_at_s
        self.finished = asyncio.Event()
        """Set once lock-step time has reached `stop_at_s`."""

    async def read(self, addresses: Sequence[int]) -> bytes:
        """Advance first (lock-step, valid encoder read), then read from that instant."""
        if (
            self.step_s is not None
            and all(a in READABLE for a in addresses)
            and any(a in _ENCODERS for a in addresses)
        ):
            for item in self.world.advance(self.step_s):
                await self.offer.record(item)
                self.offer(item)
            if self.stop_at_s is not None and self.world.t_s >= self.stop_at_s - 1e-9:
                self.finished.set()
        return await super().read(addresses)


class OutputSink:
    """A bounded queue of world outputs between the physics and the publisher.

    `put` waits for room (back-pressure: a faster-than-real-time run slows down rather
    than drop frames, so it stays deterministic); `__call__` never blocks and drops and
    counts when full (lock-step cycles run inside the register server).  Whoever steps the
    world awaits `record` for every output first: a contact goes to the contact file
    (if any) before the physics steps on.
    """

    def __init__(self, maxsize: int = 256) -> None:
        self.queue: asyncio.Queue[Output] = asyncio.Queue(maxsize)
        self.dropped = 0
        self.contacts: ContactFile | None = None

    async def record(self, item: Output) -> None:
        """Append a contact to the contact file (other outputs are not recorded)."""
        if self.contacts is not None and isinstance(item, WorldEvent) and item.kind == "collision":
            await self.contacts.append(item.detail)

    async def put(self, item: Output) -> None:
        """Record (a contact) and queue an output, waiting for room."""
        await self.record(item)
        await self.queue.put(item)

    def __call__(self, item: Output) -> None:
        """Queue an output now, or drop and count it if the queue is full."""
        try:
            self.queue.put_nowait(item)
        except asyncio.QueueFull:
            self.dropped += 1
            log.warning(
                "publisher is behind: dropped a %s (%d dropped so far)",
                type(item).__name__,
                self.dropped,
            )


@dataclass(frozen=True, slots=True)
class SimConfig:
    """What `workcell sim` was asked to do.

    Args:
        rate_hz: physics rate.
        speed: simulated seconds per wall second (1 = real time); ignored in lock-step.
        lockstep_dt_s: if set, lock-step: each controller cycle advances the world this much.
        duration_s: stop after this much simulated time (None: run until a signal).
        serial_g64: also emulate the serial G64 bridge on a pseudo-terminal.
        contacts_file: append every contact to this JSON Lines file as it begins.
        watchdog_s: the drive watchdog's timeout, simulated seconds.
        bus: how to join the cell (`protocol.runtime.bus_config_from_args`).
        chunk_s: simulated time stepped between two yields to the event loop.
    """

    rate_hz: float = 1000.0
    speed: float = 1.0
    lockstep_dt_s: float | None = None
    duration_s: float | None = None
    serial_g64: bool = False
    contacts_file: Path | None = None
    watchdog_s: float = DEFAULT_WATCHDOG_S
    bus: BusConfig = field(default_factory=BusConfig)
    chunk_s: float = 0.002

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {self.speed!r}")
        if self.lockstep_dt_s is not None and not self.lockstep_dt_s > 0:
            raise ValueError(f"lockstep step must be > 0, got {self.lockstep_dt_s!r}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s > 0):
            raise ValueError(f"watchdog_s must be > 0, got {self.watchdog_s!r}")

    @property
    def real_time(self) -> bool:
        """Paced by the wall clock at 1:1 (message stamps are then `time.time()`)."""
        return self.lockstep_dt_s is None and self.speed == 1.0


class Publisher:
    """Turns world outputs into messages: renders frames (off the loop) and sends everything."""

    def __init__(self, bus: Bus, world: SimWorld, real_time: bool, epoch_s: float) -> None:
        scenario = world.scenario
        self.bus = bus
        self.rate_hz = world.rate_hz
        self.camera = Camera(
            scenario.camera.calibration,
            scenario.camera.noise,
            seed=int(np.random.SeedSequence(scenario.seed).generate_state(1)[0]),
        )
        self.real_time = real_time
        self.epoch_s = epoch_s
        self.sent: dict[str, int] = {"frame": 0, "motor-currents": 0, "sim-event": 0}
        self.failed = 0

    def stamp(self, t_sim_s: float) -> float:
        """The wall-clock time a message carries for simulated instant `t_sim_s`."""
        return time.time() if self.real_time else self.epoch_s + t_sim_s

    async def publish(self, item: Output) -> None:
        """Send one output to its recipient (a frame is rendered first, in a worker thread)."""
        recipient: str
        msg: Message
        if isinstance(item, FrameJob):
            t = self.stamp(item.t_sim_s)
            image = await asyncio.to_thread(self.camera.render, item.obstacles, item.q_deg)
            h, w = image.shape
            recipient, msg = (
                "vision",
                Frame(seq=item.seq, t=t, width=w, height=h, encoding="gray8", data=image.tobytes()),
            )
        elif isinstance(item, CurrentsBatch):
            recipient, msg = (
                "planner",
                MotorCurrents(
                    t0=self.stamp(item.t0_sim_s),
                    rate_hz=self.rate_hz,
                    samples=item.samples,
                    dacs=item.dacs,
                ),
            )
        else:
            recipient, msg = (
                "operator",
                SimEvent(t=self.stamp(item.t_sim_s), kind=item.kind, detail=item.detail),
            )
        await self.bus.send(recipient, msg)
        self.sent[msg.code.value] += 1


async def _physics(cfg: SimConfig, world: SimWorld, sink: OutputSink) -> None:
    """Step the world against the wall clock (or as fast as `speed` allows) until the duration."""
    loop = asyncio.get_running_loop()
    start = loop.time()
    lost_s, warned_at = 0.0, -math.inf
    while cfg.duration_s is None or world.t_s < cfg.duration_s - 1e-9:
        for item in world.advance(cfg.chunk_s):
            await sink.put(item)
        delay = start + world.t_s / cfg.speed - loop.time()
        if delay < -LAG_LIMIT_S and cfg.real_time:
            start -= delay  # do not sprint to catch up; keep the pace from here
            lost_s -= delay
            if loop.time() - warned_at > LAG_WARNING_PERIOD_S:
                warned_at = loop.time()
                log.warning("physics cannot keep real time: %.1f s lost so far (CPU busy?)", lost_s)
        await asyncio.sleep(max(delay, 0.0))
    log.info("reached the duration %.3f s of simulated time", world.t_s)
    await _drain(sink)
    raise Shutdown()


async def _drain(sink: OutputSink, timeout_s: float = 5.0) -> None:
    """Let the publisher send what is queued (the last frame too) before a planned stop."""
    try:
        async with asyncio.timeout(timeout_s):
            await sink.queue.join()
    except TimeoutError:
        log.warning("stopping with %d outputs unsent", sink.queue.qsize())


async def _until_duration(regmap: WorldRegisterMap) -> None:
    """Lock-step: the controller moves time; stop once it has moved it past the duration."""
    await regmap.finished.wait()
    await _drain(regmap.offer)
    raise Shutdown()


def _print_device(path: str) -> None:
    """The serial bridge's device alone on a stdout line (logs go to stderr), for the controller."""
    print(path, flush=True)


async def _publish(publisher: Publisher, sink: OutputSink) -> None:
    while True:
        item = await sink.queue.get()
        try:
            await publisher.publish(item)
        except TransportError as err:  # a failed send loses that message, not the daemon
            publisher.failed += 1
            log.warning(
                "could not send a %s: %s (%d lost)", type(item).__name__, err, publisher.failed
            )
        finally:
            sink.queue.task_done()


async def run(cfg: SimConfig, scenario: Scenario) -> None:
    """The sim daemon: returns after a clean shutdown (signal or the end of the duration)."""
    world = SimWorld(scenario, cfg.rate_hz, watchdog_s=cfg.watchdog_s)
    sink = OutputSink()
    regmap = WorldRegisterMap(world, cfg.lockstep_dt_s, sink, cfg.duration_s)
    async with AsyncExitStack() as stack:
        bus = await stack.enter_async_context(open_bus(cfg.bus, "sim"))
        publisher = Publisher(bus, world, cfg.real_time, time.time())
        if cfg.contacts_file is not None:
            sink.contacts = await ContactFile.open(cfg.contacts_file, publisher.stamp)
            stack.push_async_callback(sink.contacts.close)
        for item in world.start():
            await sink.put(item)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="sim.signals")
                tg.create_task(_publish(publisher, sink), name="sim.publish")
                tg.create_task(serve_register_map(bus, regmap), name="sim.g64")
                # UP once the G64 server (its one subscription) hears the controller
                tg.create_task(bus.announce_when_subscribed(1), name="sim.announce")
                if cfg.lockstep_dt_s is None:
                    tg.create_task(_physics(cfg, world, sink), name="sim.physics")
                else:
                    tg.create_task(_until_duration(regmap), name="sim.lockstep")
                if cfg.serial_g64:
                    bridge = SerialBridge(regmap, cell=bus.cell)
                    tg.create_task(bridge.run(ready=_print_device), name="sim.serial-g64")
        except* Shutdown:
            pass
        log.info(
            "sim stopped at t=%.3f s: %d steps, %d frames sent, %d current batches, %d events, "
            "%d contacts, %d watchdog trips, %d outputs dropped",
            world.t_s,
            world.steps,
            publisher.sent["frame"],
            publisher.sent["motor-currents"],
            publisher.sent["sim-event"],
            len(world.truth.contacts),
            world.watchdog.trips,
            sink.dropped,
        )
