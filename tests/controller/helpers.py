"""Controller test helpers: the sim's plant in-process, in lock-step, behind the real register map.

Two harnesses:

* `LockstepArm` drives a `Supervisor` directly against `sim.plant.Plant` (read the
  encoders through `protocol.g64.EncoderUnwrapper`, one servo period per cycle): fast
  tests of the levels without a bus;
* `Rig` runs the whole `ControllerApp` (TaskGroup, inbox, outbox, watchdog) over a
  `memory://` bus against `sim.registers.PlantRegisterMap` in lock-step, with a
  planner and a vision party on the same hub.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
from collections.abc import AsyncIterator, Callable
from contextlib import AsyncExitStack, asynccontextmanager
from dataclasses import dataclass, field

import numpy as np

from cell.camera import CameraCalibration
from cell.robot import COUNTS_PER_DEG
from protocol.bus import Bus, Envelope
from protocol.codes import Code
from protocol.g64 import EncoderUnwrapper, RegisterMap, RemoteRegisterMap, serve_register_map
from protocol.messages import CONTENT_TRAJECTORY, Message, Q
from protocol.transfer import Locus, LocusMove, encode_locus
from protocol.transport.memory import MemoryTransport
from services.controller.app import ControllerApp
from services.controller.config import ControllerConfig
from services.controller.supervisor import Supervisor
from sim.params import CurrentSensorParams, JointRangeParams, PlantParams
from sim.plant import Plant
from sim.registers import PlantRegisterMap

CPD = np.asarray(COUNTS_PER_DEG)
FIG_7_6: tuple[Q, ...] = ((100.0, 0.0, 140.0), (50.0, 45.0, 100.0), (0.0, 90.0, 180.0))
"""The example path of fig 7.6 (θ1, θ2, θ3 per row; the OCR's "a" is 0)."""

_hubs = itertools.count()


def plant_params(start_deg: Q = (0.0, 0.0, 180.0), random_zero: bool = False) -> PlantParams:
    """The default plant, noise-free currents, the encoder zero at 0° unless `random_zero`."""
    return dataclasses.replace(
        PlantParams(),
        current=CurrentSensorParams(noise_a=0.0),
        joints=JointRangeParams(random_zero=random_zero),
        start_deg=start_deg,
    )


def make_config(
    idle: bool = False, calibrate: bool = False, park: bool = False
) -> ControllerConfig:
    """Defaults with the idle task, calibration and park switched as asked (off by default)."""
    base = ControllerConfig()
    return dataclasses.replace(
        base,
        idle=dataclasses.replace(base.idle, enabled=idle),
        calibration=dataclasses.replace(base.calibration, enabled=calibrate, park=park),
    )


@dataclass
class LockstepArm:
    """A Supervisor against the plant, one period per cycle, recording everything."""

    plant: Plant
    supervisor: Supervisor
    messages: list[Message]
    period_s: float
    unwrapper: EncoderUnwrapper = field(default_factory=EncoderUnwrapper)
    q_trace: list[Q] = field(default_factory=list)
    counts_trace: list[np.ndarray] = field(default_factory=list)
    t_trace: list[float] = field(default_factory=list)
    dacs_trace: list[tuple[int, int, int]] = field(default_factory=list)

    def counts(self) -> np.ndarray:
        return np.asarray(self.unwrapper.update(self.plant.encoder_counts), dtype=np.int64)

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Cycle for `seconds` of simulated time or until `until()`; returns whether it held."""
        for _ in range(int(round(seconds / self.period_s))):
            counts = self.counts()
            self.counts_trace.append(counts)
            dacs = self.supervisor.cycle(counts, self.period_s)
            self.plant.set_dacs(dacs)
            self.plant.step(self.period_s)
            self.q_trace.append(self.plant.q_deg)
            self.t_trace.append(self.plant.t_s)
            self.dacs_trace.append(dacs)
            if until is not None and until():
                return True
        return until is None

    def of(self, kind: type[Message]) -> list[Message]:
        return [m for m in self.messages if isinstance(m, kind)]


def lockstep(
    start_deg: Q = (0.0, 0.0, 180.0),
    cfg: ControllerConfig | None = None,
    work_area: Callable[[np.ndarray], np.ndarray] | None = None,
    plant: Plant | None = None,
) -> LockstepArm:
    """A started Supervisor against a fresh plant (or the one given)."""
    cfg = cfg or make_config()
    plant = plant or Plant(plant_params(start_deg), seed=7)
    messages: list[Message] = []
    area = work_area or CameraCalibration().work_area_contains
    sup = Supervisor(cfg, area, messages.append, lambda: plant.t_s)
    arm = LockstepArm(plant, sup, messages, cfg.servo.period_s)
    sup.start(arm.counts())
    return arm


def locus(path_id: int, q: tuple[Q, ...], flags: object = None, task_id: int = 1) -> Locus:
    """A locus of vital moves (or with the given per-move flags)."""
    fl = flags if flags is not None else [1] * len(q)
    return Locus(path_id, tuple(LocusMove(p, f) for p, f in zip(q, fl, strict=True)), task_id)  # type: ignore[arg-type]


@dataclass
class Rig:
    """The whole controller daemon against the in-process plant, over a memory bus."""

    plant: Plant
    app: ControllerApp
    planner: Bus
    vision: Bus
    inbox: list[Envelope]
    board_token: AsyncExitStack | None = None
    """With `open_rig(remote_board=True)`: the sim's liveliness token (close it: the board's
    party is gone from the network while its register map still answers)."""
    q_trace: list[Q] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    _waiters: list[tuple[Callable[[], bool], asyncio.Event]] = field(default_factory=list)

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    def record(self, sup: Supervisor) -> None:
        self.q_trace.append(self.plant.q_deg)
        self.modes.append(sup.mode.value)
        for pred, event in self._waiters:
            if not event.is_set() and pred():
                event.set()

    async def until(self, pred: Callable[[], bool], wall_s: float = 30.0) -> None:
        """Wait until `pred()` holds, checked every cycle."""
        event = asyncio.Event()
        self._waiters.append((pred, event))
        if pred():
            event.set()
        try:
            async with asyncio.timeout(wall_s):
                await event.wait()
        finally:
            self._waiters.remove((pred, event))

    async def sim_sleep(self, seconds: float) -> None:
        """Let `seconds` of simulated time pass."""
        end = self.plant.t_s + seconds
        await self.until(lambda: self.plant.t_s >= end)

    def received(self, kind: type[Message]) -> list[Message]:
        return [e.message for e in self.inbox if isinstance(e.message, kind)]

    async def send_locus(self, lc: Locus) -> None:
        await self.planner.send_transfer("controller", CONTENT_TRAJECTORY, encode_locus(lc))


@asynccontextmanager
async def open_rig(
    cfg: ControllerConfig | None = None,
    start_deg: Q = (0.0, 0.0, 180.0),
    random_zero: bool = False,
    setup: Callable[[Plant], None] | None = None,
    wait_ready: bool = True,
    remote_board: bool = False,
) -> AsyncIterator[Rig]:
    """Run ControllerApp as task "test.controller"; on exit cancel it (the app zeroes the DACs).

    Args:
        setup: called with the plant before the controller starts (e.g. to jam a joint).
        wait_ready: wait until the controller has calibrated (if asked) and started.
        remote_board: the plant's register map served by party "sim" on the bus (with its
            liveliness token, `Rig.board_token`), the controller reaching it through a
            `RemoteRegisterMap`, as against the sim daemon.
    """
    cfg = cfg or make_config()
    hub = f"controller-test-{next(_hubs)}"
    plant = Plant(plant_params(start_deg, random_zero), seed=3)
    if setup is not None:
        setup(plant)
    plant_map = PlantRegisterMap(plant, lockstep_dt_s=cfg.servo.period_s)
    regmap: RegisterMap = plant_map
    async with AsyncExitStack() as stack:
        transports = [await stack.enter_async_context(MemoryTransport(hub)) for _ in range(4)]
        bus = Bus(transports[0], party="controller")
        planner = Bus(transports[1], party="planner")
        vision = Bus(transports[2], party="vision")
        board_token = None
        if remote_board:
            board = Bus(transports[3], party="sim")
            server = asyncio.create_task(serve_register_map(board, plant_map), name="test.board")
            stack.callback(server.cancel)
            board_token = AsyncExitStack()
            await board_token.enter_async_context(board.announce())
            stack.push_async_callback(board_token.aclose)
            await bus.wait_matched("sim", Code.G64_REQUEST, 10.0)
            regmap = await stack.enter_async_context(RemoteRegisterMap(bus, server_party="sim"))
        inbox: list[Envelope] = []

        async def collect(party_bus: Bus) -> None:
            async with party_bus.subscribe(sender="controller", maxsize=4096) as sub:
                async for envelope in sub:
                    inbox.append(envelope)

        collectors = [
            asyncio.create_task(collect(b), name=f"test.collect.{b.party}")
            for b in (planner, vision)
        ]
        await bus.wait_matched("planner", Code.STATE, 10.0)
        await bus.wait_matched("vision", Code.ROBOT_ENTERING, 10.0)
        rig_box: list[Rig] = []
        app = ControllerApp(
            cfg, bus, regmap, throttled=False, on_cycle=lambda s: rig_box[0].record(s)
        )
        rig = Rig(plant, app, planner, vision, inbox, board_token)
        rig_box.append(rig)
        task = asyncio.create_task(app.run(), name="test.controller")
        try:
            if wait_ready:
                async with asyncio.timeout(60):
                    await app.ready.wait()
            yield rig
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            for c in collectors:
                c.cancel()
            await asyncio.gather(*collectors, return_exceptions=True)
