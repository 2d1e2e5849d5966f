"""The vision daemon: one TaskGroup of frames, arm reports and signals (§3.4, §5).

    vision.frames   camera → VisionCore (worker thread) → events → Data Processor (worker
                    thread) → ENVIRONMENT-CHANGED, SOF/BLOCKED…/EOF, ALL-CLEAR
    vision.robot    ROBOT-ENTERING / ROBOT-LEAVING from the controller
    vision.state    the controller's State telemetry: where the arm is, for its mask
    vision.world    WORLD-REQUEST from the planner → the current world again
    vision.planner-alive  the planner's liveliness appearing → the current world again
    vision.signals  SIGINT/SIGTERM → Shutdown

What goes out (docs/ARCHITECTURE.md §4):

- a confirmed change → ENVIRONMENT-CHANGED(seq, reason, frame_t) to the planner and
  the controller, then the BLOCKED transfer to the planner (empty = SOF, EOF);
- the bench has become empty (dark pixels below the background noise) → the empty
  transfer (unless the last one already was) and ALL-CLEAR to the controller;
- the planner appears (started, restarted, back after a router outage) or asks
  (WORLD-REQUEST) → the current world again: the latest transfer (empty when the bench is
  clear), since vision sends only on a change and a put while the router is down is lost.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections import Counter
from contextlib import AsyncExitStack

from cell.cspace import warm_up
from protocol.bus import Bus
from protocol.codes import Code
from protocol.errors import TransportError
from protocol.messages import (
    CONTENT_BLOCKED,
    AllClear,
    ArmMode,
    EnvironmentChanged,
    RobotEntering,
    RobotLeaving,
    State,
    WorldRequest,
)
from protocol.runtime import Shutdown, open_bus, wait_for_signals
from services.vision.config import VisionConfig
from services.vision.core import FrameResult, VisionCore, build_recogniser, default_calibration
from services.vision.dataproc import DataProcessor
from services.vision.pipeline import FrameError, bench_window_px, calibration_scan
from services.vision.sources import BusSource, CameraImage, Source, open_source, read_image

log = logging.getLogger(__name__)

PLANNER = "planner"
CONTROLLER = "controller"
POSE_UNKNOWN: frozenset[str] = frozenset({ArmMode.CALIBRATING, ArmMode.FAULT})
"""STATE modes whose angles do not say where the arm is."""


def build_core(cfg: VisionConfig) -> VisionCore:
    """The per-frame logic for the configured camera, templates and reference."""
    calibration = default_calibration(cfg.camera.width_px, cfg.camera.height_px)
    reference = None
    if cfg.camera.reference_file is not None:
        window = bench_window_px(calibration, cfg.pipeline)
        empty = read_image(cfg.camera.reference_file)
        reference = calibration_scan([empty], cfg.pipeline, window)
    return VisionCore(cfg, calibration, build_recogniser(cfg), reference=reference)


class VisionApp:
    """The daemon's loops around one VisionCore, one Data Processor and one bus.

    Args:
        cfg: configuration.
        bus: an open bus, party "vision".
        source: where frames come from.
        core: per-frame logic.
        dataproc: obstacle models → BLOCKED transfer body.
    """

    def __init__(
        self, cfg: VisionConfig, bus: Bus, source: Source, core: VisionCore, dataproc: DataProcessor
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.source = source
        self.core = core
        self.dataproc = dataproc
        self.stats: Counter[str] = Counter()
        self._change_seq = 0
        self._last_body: bytes | None = None
        self._unsent: FrameResult | None = None
        self._sending = asyncio.Lock()
        """One transfer at a time: a re-sent world must not interleave with a new one."""

    def counters(self) -> dict[str, int]:
        """Everything counted so far: frames, rejects by reason, events sent."""
        bus = Counter(self.bus.stats.reasons)
        bus["bus-dropped"] = self.bus.stats.dropped
        return dict(self.stats + self.core.stats + self.source.stats + bus)

    async def frame_loop(self) -> None:
        """Process every frame the source gives; bad frames are counted and skipped."""
        async for shot in self.source.frames():
            await self.handle(shot)
        log.warning("camera source ended; the daemon keeps running (counters: %s)", self.counters())
        await asyncio.Event().wait()

    async def handle(self, shot: CameraImage) -> FrameResult | None:
        """One frame through the pipeline and out as events."""
        try:
            result = await asyncio.to_thread(self.core.process, shot.image, shot.t)
        except FrameError as err:
            self.source.reject(err.reason, err)
            return None
        except Exception:  # a daemon survives any one bad frame
            self.source.reject("pipeline-error", f"frame {shot.seq}")
            log.exception("frame %d could not be processed", shot.seq)
            return None
        if result is None:
            return None
        log.debug(
            "frame %d: %d object(s), %d dark px, %.2f ms",
            shot.seq,
            len(result.detections),
            result.dark_px,
            1e3 * result.process_s,
        )
        if self._unsent is not None:  # what could not be sent goes with this frame
            lost, self._unsent = self._unsent, None
            result = dataclasses.replace(
                result,
                frame_t=lost.frame_t if lost.all_clear else result.frame_t,
                change=result.change or lost.change,
                all_clear=result.all_clear or lost.all_clear,
            )
        try:
            await self.report(result)
        except TransportError as err:
            self.stats["send-failed"] += 1
            self._unsent, self._last_body = result, None
            log.warning("could not report frame %d (tried again with the next): %s", shot.seq, err)
        return result

    async def report(self, result: FrameResult) -> None:
        """Send what a frame has shown."""
        if result.change is not None:
            change = result.change
            self._change_seq += 1
            msg = EnvironmentChanged(
                seq=self._change_seq, reason=change.reason, frame_t=change.frame_t
            )
            log.info(
                "environment changed (%s): %s",
                change.reason,
                ", ".join(
                    f"{d.name}@({d.centre_mm[0]:.0f},{d.centre_mm[1]:.0f})"
                    for d in change.detections
                )
                or "bench empty",
            )
            await self.bus.send(PLANNER, msg)
            await self.bus.send(CONTROLLER, msg)
            body = await asyncio.to_thread(self.dataproc.body, [d.model for d in change.detections])
            await self._transfer(body)
        if result.all_clear:
            if self._last_body != b"":
                await self._transfer(b"")
            await self.bus.send(CONTROLLER, AllClear(frame_t=result.frame_t))
            self.stats["all-clear"] += 1
            log.info(
                "all clear: %d dark px < noise level %d", result.dark_px, self.core.noise_level_px
            )

    async def _transfer(self, body: bytes) -> None:
        async with self._sending:
            await self._send_body(body)

    async def _send_body(self, body: bytes) -> None:
        transfer_id = await self.bus.send_transfer(PLANNER, CONTENT_BLOCKED, body)
        self._last_body = body
        self.stats["transfers"] += 1
        log.info("transfer %d to the planner: %d bytes", transfer_id, len(body))

    async def resend_world(self, why: str) -> None:
        """Send the planner the current world again: the latest transfer's body (b"" when
        the bench is clear).  Before the first picture is known there is none; the first
        report sends it anyway."""
        async with self._sending:  # the latest body, read while no other transfer is going
            body = self._last_body
            if body is None:
                log.info("%s: no world to re-send yet (the first picture is not known)", why)
                return
            log.info("%s: re-sending the current world", why)
            try:
                await self._send_body(body)
            except TransportError as err:
                self.stats["resend-failed"] += 1
                log.warning("could not re-send the world: %s", err)
                return
            self.stats["world-resent"] += 1

    async def world_loop(self) -> None:
        """WORLD-REQUEST from the planner (it has no world model from vision)."""
        async with self.bus.subscribe(Code.WORLD_REQUEST, sender=PLANNER, maxsize=16) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    if isinstance(env.message, WorldRequest):
                        await self.resend_world(f"the planner asks ({env.message.reason})")

    async def planner_alive_loop(self) -> None:
        """The planner's liveliness appearing: a new planner, or one back after an outage,
        may have missed transfers (put while it could not hear), so it gets the world."""
        async with self.bus.watch_alive(PLANNER) as changes:
            async for up in changes:
                if up:
                    await self.resend_world("the planner is up")

    async def robot_loop(self) -> None:
        """ROBOT-ENTERING / ROBOT-LEAVING from the controller (§3.4c)."""
        async with self.bus.subscribe(
            Code.ROBOT_ENTERING, Code.ROBOT_LEAVING, sender=CONTROLLER, maxsize=64
        ) as envelopes:
            async for env in envelopes:
                with self.bus.guard(env):
                    msg = env.message
                    if isinstance(msg, RobotEntering):
                        log.info("robot entering at %s", msg.q_deg)
                        self.core.robot_entering(msg.q_deg, time.monotonic())
                    elif isinstance(msg, RobotLeaving):
                        log.info("robot leaving at %s", msg.q_deg)
                        self.core.robot_leaving()

    async def state_loop(self) -> None:
        """The controller's State telemetry (to whomever): the arm's configuration."""
        async with self.bus.subscribe(
            Code.STATE, sender=CONTROLLER, recipient="*", maxsize=4, latest_only=True
        ) as envelopes:
            async for env in envelopes:
                with self.bus.guard(env):
                    if isinstance(env.message, State):
                        self.on_state(env.message)

    def on_state(self, msg: State) -> None:
        """Place the arm's mask; while the controller calibrates (its angles are not yet
        calibrated) or is at fault (its encoders are implausible) the arm could be anywhere,
        so the whole picture is held instead (a mask at the wrong place would leave the
        arm's own pixels in the memory: a phantom obstacle)."""
        if msg.mode in POSE_UNKNOWN:
            self.core.arm_pose_unknown(time.monotonic())
        else:
            self.core.arm_state(msg.q_deg, time.monotonic(), msg.t)

    async def serve(self) -> None:
        """Run every loop until one fails or Shutdown is raised (by wait_for_signals)."""
        async with asyncio.TaskGroup() as tg:
            tg.create_task(wait_for_signals(), name="vision.signals")
            tg.create_task(self.robot_loop(), name="vision.robot")
            tg.create_task(self.state_loop(), name="vision.state")
            tg.create_task(self.frame_loop(), name="vision.frames")
            tg.create_task(self.world_loop(), name="vision.world")
            tg.create_task(self.planner_alive_loop(), name="vision.planner-alive")
            # UP once it hears the controller (two loops), the planner and, from the sim,
            # its frames
            frames = 1 if isinstance(self.source, BusSource) else 0
            tg.create_task(self.bus.announce_when_subscribed(3 + frames), name="vision.announce")


async def run(cfg: VisionConfig, core: VisionCore | None = None) -> None:
    """The daemon: open the bus, announce, serve until SIGINT/SIGTERM.

    Args:
        cfg: configuration.
        core: the per-frame logic, if the caller built it already (to fail fast on bad
            templates or a bad reference image); default `build_core(cfg)`.
    """
    if core is None:
        core = await asyncio.to_thread(build_core, cfg)
    # the Data Processor's transform is compiled code: load it before the first frame
    load_s = await asyncio.to_thread(warm_up)
    log.info("C-space kernel loaded in %.2f s", load_s)
    async with AsyncExitStack() as stack:
        bus = await stack.enter_async_context(open_bus(cfg.bus, "vision"))
        app = VisionApp(cfg, bus, open_source(cfg.camera, bus), core, DataProcessor(cfg.data))
        log.info(
            "vision: camera %s, %dx%d, %d templates",
            cfg.camera.url,
            cfg.camera.width_px,
            cfg.camera.height_px,
            len(core.recogniser.templates),
        )
        try:
            await app.serve()
        except* Shutdown:
            log.info("vision stopped; counters: %s", app.counters())
