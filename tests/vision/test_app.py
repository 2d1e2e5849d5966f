"""The daemon's loops in-process over the memory transport: the controller's ROBOT-ENTERING
and State messages, the world re-sent to the planner, the folder source, run() with a
reference file and SIGTERM."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import time
from collections.abc import AsyncIterator
from pathlib import Path

from cell.obstacles import Cylinder
from protocol.bus import Bus, Envelope
from protocol.codes import Code
from protocol.errors import LinkClosed
from protocol.messages import (
    CONTENT_BLOCKED,
    ArmMode,
    EnvironmentChanged,
    Frame,
    RobotEntering,
    RobotLeaving,
    State,
    WorldRequest,
)
from protocol.transfer import TransferReceiver, decode_blocked
from protocol.transport.memory import MemoryTransport
from services.vision.app import VisionApp, build_core, run
from services.vision.config import BusConfig, DataConfig, VisionConfig
from services.vision.core import FrameResult
from services.vision.dataproc import DataProcessor
from services.vision.sources import BusSource, CameraImage
from sim.camera import Camera
from tests.vision.helpers import save_png
from tests.waiting import wait_until

TIMEOUT_S = 10.0
CAN = Cylinder(centre_mm=(60.0, 330.0), diameter_mm=60.0, height_mm=140.0, name="beer can upright")
BESIDE = Cylinder(centre_mm=(-150.0, 300.0), diameter_mm=60.0, height_mm=140.0, name=CAN.name)
ARM = (80.0, 15.0, 150.0)
FAST = dataclasses.replace(
    VisionConfig(),
    data=DataConfig(step_deg=10.0, method="slices"),
    # State stays fresh even on a loaded machine (staleness is tested in test_core.py).
    events=dataclasses.replace(VisionConfig().events, state_stale_s=5.0),
)


async def expect(inbox: AsyncIterator[Envelope], code: Code) -> Envelope:
    async with asyncio.timeout(TIMEOUT_S):
        while True:
            env = await anext(inbox)
            if env.message.code == code:
                return env


class CountingApp(VisionApp):
    """Counts the frames it has handled: a test sends the next one only then (the bus
    source keeps only the latest frames, so a frame sent sooner could be dropped)."""

    handled = 0

    async def handle(self, shot: CameraImage) -> FrameResult | None:
        try:
            return await super().handle(shot)
        finally:
            self.handled += 1


async def test_arm_reported_by_the_controller_is_never_an_obstacle() -> None:
    hub = MemoryTransport("vision-app-test")
    async with hub:
        vision, sim = Bus(hub, party="vision"), Bus(hub, party="sim")
        controller, planner = Bus(hub, party="controller"), Bus(hub, party="planner")
        app = CountingApp(
            FAST, vision, BusSource(FAST.camera, vision), build_core(FAST), DataProcessor(FAST.data)
        )
        camera = Camera(seed=2)
        seq = 0

        async def frames(n: int, obstacles: tuple = (), q_deg: tuple | None = None) -> None:
            nonlocal seq

            def caught_up() -> bool:
                return app.handled == seq

            for _ in range(n):
                seq += 1
                img = camera.render(obstacles, q_deg)
                msg = Frame(seq, float(seq), img.shape[1], img.shape[0], "gray8", img.tobytes())
                await sim.send("vision", msg)
                await wait_until(caught_up, TIMEOUT_S, what=f"frame {seq} handled")

        async with (
            planner.subscribe(sender="vision", maxsize=4096) as to_planner,
            controller.subscribe(sender="vision") as to_controller,
            asyncio.TaskGroup() as tg,
        ):
            tasks = [
                tg.create_task(app.frame_loop(), name="t.frames"),
                tg.create_task(app.robot_loop(), name="t.robot"),
                tg.create_task(app.state_loop(), name="t.state"),
            ]
            await sim.wait_matched("vision", Code.FRAME, TIMEOUT_S)
            await controller.wait_matched("vision", Code.ROBOT_ENTERING, TIMEOUT_S)
            await controller.wait_matched("planner", Code.STATE, TIMEOUT_S)
            await frames(5)
            await expect(to_controller, Code.ALL_CLEAR)
            # The arm comes under the camera: ROBOT-ENTERING, then State telemetry with q.
            await controller.send("vision", RobotEntering(q_deg=ARM))
            state = State(0.0, ARM, ARM, (128, 128, 128), "following", 1, 1)
            for _ in range(3):
                await controller.send("planner", state)
                await frames(4, q_deg=ARM)
            assert app.stats["transfers"] == 1  # only the start-up one: the arm is no obstacle
            # A can is put down beside the arm: it is seen, the arm is not.
            await controller.send("planner", state)
            await frames(5, obstacles=(BESIDE,), q_deg=ARM)
            env = await expect(to_planner, Code.ENVIRONMENT_CHANGED)
            assert isinstance(env.message, EnvironmentChanged) and env.message.reason == "appeared"
            await expect(to_planner, Code.END_OF_FILE)
            await controller.send("vision", RobotLeaving(q_deg=ARM))
            await frames(5, obstacles=(BESIDE,))
            for task in tasks:
                task.cancel()
        assert [d.name for d in app.core.detector.reported] == ["beer can upright"]
        assert app.stats["transfers"] == 2


async def test_run_with_a_folder_camera_and_a_reference_file(tmp_path: Path) -> None:
    camera = Camera(seed=4)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(4):
        save_png(folder / f"{i:03d}.png", camera.render([CAN]))
    (folder / "004.png").write_bytes(b"broken")
    reference = save_png(tmp_path / "empty.png", camera.render([]))
    cfg = dataclasses.replace(
        FAST,
        camera=dataclasses.replace(
            FAST.camera, url=f"dir:{folder}", reference_file=reference, folder_period_s=0.01
        ),
        bus=BusConfig(transport="memory://vision-run-test"),
    )
    hub = MemoryTransport("vision-run-test")
    async with hub:
        planner = Bus(hub, party="planner")
        async with planner.subscribe(sender="vision", maxsize=4096) as inbox:
            daemon = asyncio.create_task(run(cfg), name="t.vision")
            env = await expect(inbox, Code.ENVIRONMENT_CHANGED)
            assert env.message.reason == "appeared"
            body = None
            rx = TransferReceiver(CONTENT_BLOCKED)
            async with asyncio.timeout(TIMEOUT_S):
                while body is None:
                    body = rx.offer((await anext(inbox)).message)
            step, blocked = decode_blocked(body)
            assert step == 10.0 and blocked.any()
            os.kill(os.getpid(), signal.SIGTERM)  # wait_for_signals has its handler installed
            async with asyncio.timeout(TIMEOUT_S):
                await daemon


class FlakyLink(MemoryTransport):
    """A memory transport whose sends fail while `down` (a router that went away)."""

    down = False

    async def publish(self, key: str, payload: bytes) -> None:
        if self.down:
            raise LinkClosed(self.url)
        await super().publish(key, payload)


async def test_what_could_not_be_sent_goes_with_the_next_frame() -> None:
    async with FlakyLink("vision-flaky") as link, MemoryTransport("vision-flaky") as peer:
        vision, controller = Bus(link, party="vision"), Bus(peer, party="controller")
        app = VisionApp(
            FAST, vision, BusSource(FAST.camera, vision), build_core(FAST), DataProcessor(FAST.data)
        )
        camera = Camera(seed=6)
        async with controller.subscribe(Code.ALL_CLEAR, sender="vision") as inbox:
            for i in range(FAST.camera.calibration_frames):
                await app.handle(CameraImage(camera.render([]), float(i), i))
            link.down = True
            result = await app.handle(CameraImage(camera.render([]), 10.0, 10))
            assert result is not None and result.all_clear
            assert app.stats["send-failed"] == 1
            link.down = False
            await app.handle(CameraImage(camera.render([]), 11.0, 11))
            env = await expect(inbox, Code.ALL_CLEAR)
            assert env.message.frame_t == 10.0


def test_state_while_calibrating_holds_the_whole_picture() -> None:
    """The angles of a calibrating controller are uncalibrated: vision must not mask (and
    so remember) the wrong pixels, nor take the arm for an obstacle, so it holds the whole
    picture; the first calibrated State gives the arm's mask."""
    vision = Bus(MemoryTransport("vision-state-test"), party="vision")
    app = VisionApp(
        FAST, vision, BusSource(FAST.camera, vision), build_core(FAST), DataProcessor(FAST.data)
    )
    calibrating = State(0.0, ARM, ARM, (128, 128, 128), ArmMode.CALIBRATING, 0, 0)
    for _ in range(3):
        app.on_state(calibrating)
    held = app.core.arm_mask(now_s=time.monotonic())
    assert held is not None and held.all()
    app.on_state(dataclasses.replace(calibrating, mode=ArmMode.FOLLOWING))
    mask = app.core.arm_mask(now_s=time.monotonic())
    assert mask is not None and mask.any() and not mask.all()


async def test_the_world_is_re_sent_when_the_planner_appears_or_asks() -> None:
    """Vision sends a transfer only on a change; a planner that starts (or comes back)
    later gets the current world when its token appears, and whenever it asks."""
    hub = MemoryTransport("vision-resend-test")
    async with hub:
        vision, planner = Bus(hub, party="vision"), Bus(hub, party="planner")
        app = VisionApp(
            FAST, vision, BusSource(FAST.camera, vision), build_core(FAST), DataProcessor(FAST.data)
        )
        camera = Camera(seed=3)
        receiver = TransferReceiver(CONTENT_BLOCKED)

        async def next_world(inbox: AsyncIterator[Envelope]) -> bytes:
            async with asyncio.timeout(TIMEOUT_S):
                while True:
                    body = receiver.offer((await anext(inbox)).message)
                    if body is not None:
                        return body

        async with (
            planner.subscribe(
                Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE, sender="vision", maxsize=4096
            ) as inbox,
            asyncio.TaskGroup() as tg,
        ):
            loops = [
                tg.create_task(app.world_loop(), name="t.world"),
                tg.create_task(app.planner_alive_loop(), name="t.planner-alive"),
            ]
            await planner.wait_matched("vision", Code.WORLD_REQUEST, TIMEOUT_S)
            await planner.send("vision", WorldRequest("start"))  # no picture yet: nothing
            for i in range(FAST.camera.calibration_frames + 3):
                await app.handle(CameraImage(camera.render([CAN]), float(i), i))
            first = await next_world(inbox)
            assert first and decode_blocked(first)[1].any()
            assert app.stats["world-resent"] == 0
            async with planner.announce():  # a planner appears
                assert await next_world(inbox) == first
                await planner.send("vision", WorldRequest("vision is back"))
                assert await next_world(inbox) == first
            assert app.stats["world-resent"] == 2 and app.stats["transfers"] == 3
            for loop in loops:
                loop.cancel()
