"""The §3.4 scenario on a real zenoh router: the vision daemon as a subprocess, a test
publisher of sim-rendered frames, and test subscribers in the planner's and the
controller's place.  Bad frames, garbage and a camera that stops are survived."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from collections.abc import AsyncIterator, Sequence
from pathlib import Path

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import Cylinder, Obstacle
from protocol.bus import Bus, Envelope
from protocol.codes import Code
from protocol.keys import key
from protocol.messages import (
    CONTENT_BLOCKED,
    AllClear,
    EnvironmentChanged,
    Frame,
)
from protocol.transfer import TransferReceiver, decode_blocked
from protocol.transport.zenoh import ZenohTransport
from services.vision.templates import load_templates
from sim.camera import Camera
from tests.waiting import wait_until

TIMEOUT_S = 20.0
PERIOD_S = 0.04
CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="beer can upright")


class Publisher:
    """Sends sim-rendered frames of the current scene, sim → vision, every PERIOD_S."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.camera = Camera(seed=3)
        self.obstacles: Sequence[Obstacle] = ()
        self.seq = 0
        self.paused = asyncio.Event()
        self.sent_t: dict[float, tuple[Obstacle, ...]] = {}

    async def frame(self, width: int | None = None, data: bytes | None = None) -> float:
        self.seq += 1
        t = 1000.0 + self.seq * PERIOD_S
        image = self.camera.render(self.obstacles)
        h, w = image.shape
        msg = Frame(
            seq=self.seq,
            t=t,
            width=width or w,
            height=h,
            encoding="gray8",
            data=image.tobytes() if data is None else data,
        )
        self.sent_t[t] = tuple(self.obstacles)
        await self.bus.send("vision", msg)
        return t

    async def run(self) -> None:
        while True:
            if not self.paused.is_set():
                await self.frame()
            await asyncio.sleep(PERIOD_S)  # time is what is simulated: the camera's frame rate


class Output:
    """A daemon's output as it comes, to wait for what it reports and read it all at the end."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    async def read(self, stream: asyncio.StreamReader) -> None:
        """Collect lines until the process closes its output."""
        async for line in stream:
            self.lines.append(line.decode(errors="replace"))

    def has(self, text: str) -> bool:
        """Has the daemon printed `text` yet?"""
        return any(text in line for line in self.lines)

    def text(self) -> str:
        return "".join(self.lines)


@contextlib.asynccontextmanager
async def vision_daemon(port: int, config: Path) -> AsyncIterator[asyncio.subprocess.Process]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "services.vision", "--config", str(config),
        "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "-v",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
    )  # fmt: skip
    try:
        yield proc
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def next_message(inbox: AsyncIterator[Envelope], *codes: Code) -> Envelope:
    """The next envelope with one of `codes` (others are skipped)."""
    async with asyncio.timeout(TIMEOUT_S):
        while True:
            env = await anext(inbox)
            if env.message.code in codes:
                return env


async def test_scenario_events_on_a_real_router(tcp_port: int, tmp_path: Path) -> None:
    config = tmp_path / "vision.toml"
    config.write_text("[camera]\nstall_s = 0.3\n[events]\ndebounce_frames = 3\n")
    planner_codes = (Code.ENVIRONMENT_CHANGED, Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE)
    async with (
        ZenohTransport("router", listen=[f"tcp/127.0.0.1:{tcp_port}"]),
        ZenohTransport("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as link,
    ):
        sim = Bus(link, party="sim")
        planner, controller = Bus(link, party="planner"), Bus(link, party="controller")
        async with (
            planner.subscribe(*planner_codes, sender="vision", maxsize=4096) as to_planner,
            controller.subscribe(
                Code.ENVIRONMENT_CHANGED, Code.ALL_CLEAR, sender="vision"
            ) as to_controller,
            vision_daemon(tcp_port, config) as proc,
        ):
            await sim.wait_matched("vision", Code.FRAME, TIMEOUT_S)
            publisher = Publisher(sim)
            output = Output()
            assert proc.stdout is not None
            async with asyncio.TaskGroup() as tg:
                reader = tg.create_task(output.read(proc.stdout), name="test.vision-output")
                task = tg.create_task(publisher.run(), name="test.publisher")
                rx = TransferReceiver(CONTENT_BLOCKED)

                async def transfer() -> tuple[list[Code], bytes]:
                    codes, body = [], None
                    while body is None:
                        env = await next_message(to_planner, *planner_codes[1:])
                        codes.append(env.message.code)
                        body = rx.offer(env.message)
                    return codes, body

                # Start-up on the empty bench: SOF immediately followed by EOF, and ALL-CLEAR.
                codes, body = await transfer()
                assert codes == [Code.START_OF_FILE, Code.END_OF_FILE] and body == b""
                assert isinstance(
                    (await next_message(to_controller, Code.ALL_CLEAR)).message, AllClear
                )

                # A beer can appears: ENVIRONMENT-CHANGED to both, then SOF, BLOCKED..., EOF.
                publisher.obstacles = (CAN,)
                first_t = (
                    max(publisher.sent_t) + PERIOD_S
                )  # the next frame is the first with the can
                for inbox in (to_planner, to_controller):
                    env = await next_message(inbox, Code.ENVIRONMENT_CHANGED)
                    assert isinstance(env.message, EnvironmentChanged)
                    assert env.message.reason == "appeared"
                    assert env.message.frame_t >= first_t - 1e-9
                    assert publisher.sent_t[env.message.frame_t] == (CAN,)
                codes, body = await transfer()
                assert codes[0] == Code.START_OF_FILE and codes[-1] == Code.END_OF_FILE
                assert Code.BLOCKED in codes
                step, blocked = decode_blocked(body)
                truth = blocked_units([CAN], JointGrid(step))
                assert step == 5.0 and blocked.shape == truth.shape
                assert abs(int(blocked.sum()) - int(truth.sum())) < 0.05 * truth.sum()

                # The camera stops for a while, sends bad input, then comes back; each is
                # taken in (the daemon says so) before the next.
                publisher.paused.set()
                await wait_until(lambda: output.has("camera: camera-stalled"), TIMEOUT_S)
                await publisher.frame(width=100)
                await wait_until(lambda: output.has("camera: wrong-size (1 so far)"), TIMEOUT_S)
                await publisher.frame(data=b"\x00" * 17)
                await wait_until(lambda: output.has("camera: wrong-size (2 so far)"), TIMEOUT_S)
                await link.publish(key("rm501", "sim", "vision", Code.FRAME), b"not msgpack")
                await wait_until(lambda: output.has("rejected workcell/rm501/sim/vision/frame"))
                publisher.paused.clear()

                # The bench is emptied: ENVIRONMENT-CHANGED (removed), SOF+EOF, ALL-CLEAR.
                publisher.obstacles = ()
                env = await next_message(to_controller, Code.ENVIRONMENT_CHANGED)
                assert (
                    isinstance(env.message, EnvironmentChanged) and env.message.reason == "removed"
                )
                env = await next_message(to_planner, Code.ENVIRONMENT_CHANGED)
                assert env.message.reason == "removed"
                codes, body = await transfer()
                assert codes == [Code.START_OF_FILE, Code.END_OF_FILE] and body == b""
                assert isinstance(
                    (await next_message(to_controller, Code.ALL_CLEAR)).message, AllClear
                )
                task.cancel()
                proc.send_signal(signal.SIGTERM)
                async with asyncio.timeout(TIMEOUT_S):
                    await proc.wait()
                    await reader
            log = output.text()
            assert proc.returncode == 0, log[-3000:]
    for reason in ("wrong-size", "camera-stalled", "undecodable"):
        assert reason in log, f"{reason} not logged:\n{log[-3000:]}"
    assert "vision stopped; counters" in log


async def test_learn_from_the_bus(tcp_port: int, tmp_path: Path) -> None:
    """`workcell vision learn NAME --camera bus` takes the next sim frame from the router."""
    templates = tmp_path / "t.toml"
    tin = Cylinder(centre_mm=(30.0, 330.0), diameter_mm=100.0, height_mm=40.0)
    async with (
        ZenohTransport("router", listen=[f"tcp/127.0.0.1:{tcp_port}"]),
        ZenohTransport("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as link,
    ):
        publisher = Publisher(Bus(link, party="sim"))
        publisher.obstacles = (tin,)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "services.cli", "vision", "learn", "biscuit tin",
            "--camera", "bus", "--height-mm", "40", "--templates", str(templates),
            "--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
        )  # fmt: skip
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(publisher.run(), name="test.publisher")
            async with asyncio.timeout(TIMEOUT_S):
                out, _ = await proc.communicate()
            task.cancel()
    assert proc.returncode == 0, out.decode()[-2000:]
    (learned,) = load_templates(templates)
    assert learned.name == "biscuit tin" and learned.height_mm == 40.0
    assert abs(learned.diameter_mm - 100.0) < 4.0
