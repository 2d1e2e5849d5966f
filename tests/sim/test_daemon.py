"""sim.daemon: the world's schedule and truth in-process; the daemon as a subprocess on zenoh."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import time
import tomllib
from asyncio.subprocess import Process
from collections.abc import AsyncIterator
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

from cell.camera import CameraCalibration
from protocol.bus import Bus
from protocol.codes import Code
from protocol.g64 import G64Arm, RemoteRegisterMap
from protocol.g64.registers import DAC_ADDRESSES, ENCODER_ADDRESSES
from protocol.messages import Frame, MotorCurrents, SimEvent
from protocol.transport.zenoh import ZenohTransport
from sim.contacts import read_contacts
from sim.daemon import CurrentsBatch, FrameJob, OutputSink, SimWorld, WorldEvent, WorldRegisterMap
from sim.scenario import Scenario, parse_scenario
from tests.processes import workcell_process

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 20.0

QUIET = """
seed = 5
[camera]
fps = 10
[plant.current]
noise_a = 0.0
"""


def scenario(extra: str = "") -> Scenario:
    return parse_scenario(tomllib.loads(QUIET + extra))


def run_world(
    world: SimWorld, seconds: float, dacs: tuple[int, int, int] = (0x80, 0x80, 0x80)
) -> list[object]:
    world.plant.set_dacs(dacs)
    out: list[object] = list(world.start())
    while world.t_s < seconds - 1e-9:
        out += world.advance(0.01)
    return out


def test_frames_currents_and_events_follow_the_schedule() -> None:
    sc = scenario(
        """
[[event]]
t_s = 0.25
add = { shape = "cylinder", name = "can", centre = [0.0, 310.0], diameter = 60, height = 140 }
[[event]]
t_s = 0.5
remove = "can"
"""
    )
    world = SimWorld(sc, rate_hz=1000.0, currents_per_batch=50)
    out = run_world(world, 1.0)
    frames = [o for o in out if isinstance(o, FrameJob)]
    assert [round(f.t_sim_s, 3) for f in frames] == [round(0.1 * k, 3) for k in range(11)]
    assert [f.seq for f in frames] == list(range(1, 12))
    assert [len(f.obstacles) for f in frames] == [0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0]
    batches = [o for o in out if isinstance(o, CurrentsBatch)]
    assert len(batches) == 20 and all(len(b.samples) == 50 for b in batches)
    assert batches[1].t0_sim_s == pytest.approx(0.051)
    events = [o for o in out if isinstance(o, WorldEvent)]
    assert [(e.kind, e.detail["name"]) for e in events] == [
        ("obstacle-added", "can"),
        ("obstacle-removed", "can"),
    ]
    assert events[0].detail["obstacle"]["diameter_mm"] == 60.0  # type: ignore[index]
    assert world.steps == 1000


def test_deterministic_for_a_seed() -> None:
    sc = scenario()
    a = run_world(SimWorld(sc), 0.5, (0xA0, 0x90, 0x70))
    b = run_world(SimWorld(sc), 0.5, (0xA0, 0x90, 0x70))
    assert a == b


def test_a_collision_is_recorded_and_a_free_run_records_none() -> None:
    # A box right in front of the arm at park (the arm lies along +X); drive the base into it.
    wall = (
        '[[obstacle]]\nshape = "box"\nname = "wall"\n'
        "centre = [250.0, 150.0]\nsize = [200.0, 40.0, 300.0]\n"
    )
    world = SimWorld(scenario(wall))
    out = run_world(world, 1.0, (0xFF, 0x80, 0x80))
    hits = [o for o in out if isinstance(o, WorldEvent) and o.kind == "collision"]
    assert hits and hits[0].detail["obstacle"] == "wall"
    assert world.truth.contacts[0].obstacle == "wall"
    assert world.plant.q_deg[0] < 20.0  # the arm is stopped by the wall
    free = SimWorld(scenario())
    out = run_world(free, 1.0, (0xFF, 0x80, 0x80))
    assert not [o for o in out if isinstance(o, WorldEvent) and o.kind == "collision"]
    assert free.plant.q_deg[0] > 40.0


POST_ON_THE_ARM = (
    "[[event]]\nt_s = 0.1\n"
    'add = { shape = "cylinder", name = "post", centre = [300.0, 0.0], diameter = 60, '
    "height = 300 }\n"
)
"""A tall post put down at 0.1 s right under the parked arm's forearm (it lies along +X)."""


def test_an_obstacle_waits_until_the_arm_is_out_of_the_way() -> None:
    world = SimWorld(scenario(POST_ON_THE_ARM))
    out = run_world(world, 0.3)  # the arm stays parked: the post is held
    assert "post" in world.held and world.obstacles == ()
    assert not [o for o in out if isinstance(o, WorldEvent)]
    frames = [o for o in out if isinstance(o, FrameJob)]
    assert frames and all(f.obstacles == () for f in frames)
    world.plant.set_dacs((0xFF, 0x80, 0x80))  # swing the base away
    out = []
    while world.t_s < 1.5:
        out += world.advance(0.01)
    (placed,) = [o for o in out if isinstance(o, WorldEvent) and o.kind == "obstacle-added"]
    assert placed.detail["name"] == "post" and placed.t_sim_s > 0.3
    assert world.held == {} and [o.name for o in world.obstacles] == ["post"]
    assert world.truth.clearances_mm(world.plant.q_deg)["post"] > 0.0
    assert not [o for o in out if isinstance(o, WorldEvent) and o.kind == "collision"]
    assert world.truth.contacts == []


def test_a_held_obstacle_removed_before_it_is_put_down_never_appears() -> None:
    world = SimWorld(scenario(POST_ON_THE_ARM + '[[event]]\nt_s = 0.2\nremove = "post"\n'))
    out = run_world(world, 0.4)
    assert world.held == {} and world.obstacles == ()
    assert not [o for o in out if isinstance(o, WorldEvent)]


def test_the_placing_clearance_is_the_scenarios() -> None:
    # A can 140 mm tall under the parked forearm: ~15 mm below it, so held at the default
    # 30 mm, put down at once when the scenario only asks that it not touch the arm.
    can = POST_ON_THE_ARM.replace("height = 300", "height = 140")
    world = SimWorld(scenario(can))
    run_world(world, 0.3)
    assert "post" in world.held
    world = SimWorld(dataclasses.replace(scenario(can), place_clearance_mm=0.0))
    out = run_world(world, 0.3)
    assert [o.kind for o in out if isinstance(o, WorldEvent)] == ["obstacle-added"]
    assert 0 < world.truth.clearances_mm(world.plant.q_deg)["post"] < 30.0


async def test_lockstep_register_map_advances_the_world_per_encoder_read() -> None:
    world = SimWorld(scenario())
    sink = OutputSink(maxsize=1000)
    regmap = WorldRegisterMap(world, 0.01, sink)
    arm = G64Arm(regmap)
    for _ in range(30):
        await arm.cycle((0x80, 0x80, 0x80))
    assert world.t_s == pytest.approx(0.30)
    await regmap.write({DAC_ADDRESSES[0]: 0x90})  # a write alone does not move time
    assert world.t_s == pytest.approx(0.30)
    with pytest.raises(Exception, match="not readable"):
        await regmap.read([ENCODER_ADDRESSES[0][0], 0x12345])
    assert world.t_s == pytest.approx(0.30)  # a refused cycle does not either
    kinds = {type(sink.queue.get_nowait()).__name__ for _ in range(sink.queue.qsize())}
    assert kinds == {"FrameJob", "CurrentsBatch"}


async def test_world_watchdog_cuts_the_drive_when_the_cycles_stop_and_reports_it() -> None:
    """Real time: the physics checks the watchdog every step, so it fires with no cycle at all."""
    world = SimWorld(scenario())
    regmap = WorldRegisterMap(world, None, OutputSink())
    arm = G64Arm(regmap)
    out: list[object] = []
    for _ in range(100):  # a controller's 100 Hz: never trips
        assert not (await arm.cycle((0xC0, 0x80, 0x70))).watchdog_tripped
        out += world.advance(0.01)
    t_last_write = world.t_s
    await arm.cycle((0xC0, 0x80, 0x70))
    while world.t_s < t_last_write + 0.1 - 1e-9:  # then the controller dies
        out += world.advance(0.01)
    trips = [o for o in out if isinstance(o, WorldEvent) and o.kind == "watchdog-tripped"]
    assert len(trips) == 1, trips
    assert trips[0].t_sim_s == pytest.approx(t_last_write + 0.03)
    assert trips[0].detail == {
        "t_sim_s": trips[0].t_sim_s,
        "dacs": [0xC0, 0x80, 0x70],
        "zeroed": ["base", "elbow"],
    }
    assert world.plant.dacs == (0x80, 0x80, 0x80)
    assert (await arm.cycle((0xC0, 0x80, 0x70))).watchdog_tripped  # latched, drive refused
    assert world.plant.dacs == (0x80, 0x80, 0x80)


def test_render_cli_writes_a_png_that_opencv_reads(tmp_path: Path) -> None:
    out = tmp_path / "frame.png"
    from sim.cli import main

    code = main(
        [
            "render",
            "--scene",
            str(ROOT / "scenes" / "two_obstacles.toml"),
            "--pose",
            "90,30,120",
            "--width",
            "320",
            "--height",
            "200",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (200, 320) and img.dtype == np.uint8
    assert (img < 100).sum() > 2000 and (img > 150).sum() > 20000
    # Bad input: a clear message and exit code 2, nothing written.
    bad = tmp_path / "bad.toml"
    bad.write_text('[[obstacle]]\nshape = "teapot"\n')
    assert main(["render", "--scene", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(SystemExit):
        main(["render", "--scene", str(bad), "--pose", "0,0,0", "--out", str(out)])


@asynccontextmanager
async def router(port: int) -> AsyncIterator[ZenohTransport]:
    async with ZenohTransport("router", listen=[f"tcp/127.0.0.1:{port}"]) as r:
        yield r


def sim_process(args: list[str], log_path: Path) -> AbstractAsyncContextManager[Process]:
    """`workcell sim ARGS` as a subprocess: logs (stderr) to `log_path`, stdout piped."""
    return workcell_process("sim", args, log_path)


async def test_daemon_publishes_frames_and_answers_g64_then_exits_0_on_sigterm(
    tcp_port: int, tmp_path: Path
) -> None:
    path = tmp_path / "sc.toml"
    path.write_text(
        "seed = 1\n[camera]\nfps = 20\n"
        '[[obstacle]]\nshape = "cylinder"\nname = "can"\n'
        "centre = [0.0, 310.0]\ndiameter = 60\nheight = 140\n"
    )
    bus_args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}"]
    async with (
        router(tcp_port),
        ZenohTransport("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as t,
    ):
        vision = Bus(t, party="vision")
        planner = Bus(t, party="planner")
        operator = Bus(t, party="operator")
        async with (
            vision.subscribe(Code.FRAME, sender="sim", maxsize=8, latest_only=True) as frames,
            planner.subscribe(Code.MOTOR_CURRENTS, sender="sim") as currents,
            operator.subscribe(Code.SIM_EVENT, sender="sim") as events,
            sim_process(["--scenario", str(path), *bus_args], tmp_path / "sim.log") as proc,
        ):
            async with asyncio.timeout(TIMEOUT_S):
                frame = (await anext(frames)).message
                batch = (await anext(currents)).message
                event = (await anext(events)).message
            assert isinstance(frame, Frame) and frame.encoding == "gray8"
            img = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width)
            cal = CameraCalibration()
            mask = cv2.threshold(cv2.medianBlur(img, 3), 110, 255, cv2.THRESH_BINARY_INV)[1]
            m = cv2.moments(mask, binaryImage=True)
            u, v = cal.mm_to_px([0.0, 310.0])
            assert abs(m["m10"] / m["m00"] - u) < 2 and abs(m["m01"] / m["m00"] - v) < 2
            assert abs(frame.t - time.time()) < 5.0  # wall clock in real time
            assert (
                isinstance(batch, MotorCurrents)
                and batch.rate_hz == 1000.0
                and len(batch.samples) == 50
            )
            assert isinstance(event, SimEvent) and event.kind == "obstacle-added"
            controller = Bus(t, party="controller")
            regmap = RemoteRegisterMap(controller, server_party="sim", timeout_s=2.0)
            async with asyncio.timeout(TIMEOUT_S):
                reading = await G64Arm(regmap).cycle((0x80, 0x80, 0x80))
                again = await G64Arm(regmap).cycle(None)
            # Undriven at park: the elbow sits on its limit switch, the encoders barely move.
            assert reading.limits[2] and all(0 <= c < 1 << 16 for c in reading.counts)
            assert max(abs(a - b) for a, b in zip(reading.counts, again.counts, strict=True)) < 100
            with pytest.raises(Exception, match="not readable"):
                async with asyncio.timeout(TIMEOUT_S):
                    await regmap.read([0x12345])
            async with asyncio.timeout(TIMEOUT_S):
                assert len((await G64Arm(regmap).cycle(None)).counts) == 3  # still serving
            proc.send_signal(signal.SIGTERM)
            code = await asyncio.wait_for(proc.wait(), TIMEOUT_S)
            output = (tmp_path / "sim.log").read_text()
            assert code == 0, output
            assert "sim stopped" in output


async def test_lockstep_daemon_moves_only_when_the_controller_cycles(
    tcp_port: int, tmp_path: Path
) -> None:
    path = tmp_path / "sc.toml"
    path.write_text("seed = 2\n[camera]\nfps = 10\n")
    bus_args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}"]
    async with (
        router(tcp_port),
        ZenohTransport("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as t,
    ):
        vision = Bus(t, party="vision")
        async with (
            vision.subscribe(Code.FRAME, sender="sim", maxsize=64) as frames,
            sim_process(
                ["--scenario", str(path), "--lockstep", "--lockstep-dt", "0.01", *bus_args],
                tmp_path / "sim.log",
            ) as proc,
        ):
            regmap = RemoteRegisterMap(
                Bus(t, party="controller"), server_party="sim", timeout_s=2.0
            )
            arm = G64Arm(regmap)
            async with asyncio.timeout(TIMEOUT_S):
                first = (await anext(frames)).message  # the frame at t = 0
                for _ in range(25):  # 0.25 s of simulated time: frames at 0.1 and 0.2 s
                    await arm.cycle((0x80, 0x80, 0x80))
                later = [(await anext(frames)).message for _ in range(2)]
            assert isinstance(first, Frame) and all(isinstance(f, Frame) for f in later)
            assert [first.seq] + [f.seq for f in later] == [1, 2, 3]  # type: ignore[attr-defined]
            # Off real time, timestamps follow simulated time: frames 0.1 s apart exactly.
            assert later[0].t - first.t == pytest.approx(0.1, abs=1e-6)  # type: ignore[attr-defined]
            os.kill(proc.pid, signal.SIGINT)
            assert await asyncio.wait_for(proc.wait(), TIMEOUT_S) == 0


async def test_serial_g64_bridge_on_a_pty(tcp_port: int, tmp_path: Path) -> None:
    """--serial-g64 prints a device; the controller's serial hookup cycles the plant through it."""
    from protocol.g64 import open_register_map

    path = tmp_path / "sc.toml"
    path.write_text("seed = 3\n")
    bus_args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}"]
    async with (
        router(tcp_port),
        sim_process(
            ["--scenario", str(path), "--serial-g64", *bus_args], tmp_path / "sim.log"
        ) as proc,
    ):
        assert proc.stdout is not None
        async with asyncio.timeout(TIMEOUT_S):
            device = (await proc.stdout.readline()).decode().strip()
        assert device.startswith("/dev/pts/")
        async with (
            asyncio.timeout(TIMEOUT_S),
            open_register_map(f"serial://{device}?baud=115200") as regmap,
        ):
            reading = await G64Arm(regmap).cycle((0x80, 0x80, 0x80))
        assert reading.limits[2]  # the elbow at park sits on its switch
        proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(proc.wait(), TIMEOUT_S) == 0, (
            tmp_path / "sim.log"
        ).read_text()


async def test_faster_than_real_time_stops_at_the_duration(tcp_port: int, tmp_path: Path) -> None:
    """--speed 10 --duration 2: 2 simulated s in ~0.2 s, stamps on simulated time, exit 0 alone."""
    path = tmp_path / "sc.toml"
    path.write_text("seed = 4\n[camera]\nfps = 10\n")
    bus_args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}"]
    args = ["--scenario", str(path), "--speed", "10", "--duration", "2", *bus_args]
    async with (
        router(tcp_port),
        ZenohTransport("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as t,
    ):
        vision = Bus(t, party="vision")
        async with (
            vision.subscribe(Code.FRAME, sender="sim", maxsize=64) as frames,
            sim_process(args, tmp_path / "sim.log") as proc,
        ):
            got: list[Frame] = []
            async with asyncio.timeout(TIMEOUT_S):
                async for envelope in frames:
                    assert isinstance(envelope.message, Frame)
                    got.append(envelope.message)
                    if envelope.message.seq == 21:  # the frame at t = 2.0 s
                        break
            assert await asyncio.wait_for(proc.wait(), TIMEOUT_S) == 0
    seqs = [f.seq for f in got]
    assert seqs == sorted(seqs) and seqs[-1] == 21
    gaps = np.diff([f.t for f in got]) / np.diff(seqs)
    np.testing.assert_allclose(gaps, 0.1, atol=1e-6)


def test_sim_cli_refuses_bad_input_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[[event]]\nt_s = 1.0\nremove = "ghost"\n')
    assert main(["sim", "--scenario", str(bad)]) == 2
    assert "no obstacle named 'ghost'" in capsys.readouterr().err
    assert main(["sim", "--scenario", str(tmp_path / "missing.toml")]) == 2
    with pytest.raises(SystemExit):
        main(["sim", "--scenario", str(bad), "--speed", "0"])
    with pytest.raises(SystemExit):
        main(["sim", "--scenario", str(bad), "--watchdog-ms", "0"])


def test_frames_show_a_gliding_obstacle_where_it_is() -> None:
    sc = scenario(
        '[[obstacle]]\nshape = "box"\nname = "b"\ncentre = [0.0, 300.0]\nsize = [40, 40, 40]\n'
        '[[event]]\nt_s = 0.0\nmove = "b"\nby_mm = [100.0, 0.0]\nduration_s = 1.0\n'
    )
    frames = [o for o in run_world(SimWorld(sc), 1.2) if isinstance(o, FrameJob)]
    for f in frames:
        (box,) = f.obstacles
        expect = 100.0 * min(f.t_sim_s, 1.0)
        assert box.centre_mm[0] == pytest.approx(expect, abs=1e-6)  # type: ignore[union-attr]


def test_sim_without_a_router_gives_up_clearly(
    tcp_port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim.cli import main

    path = tmp_path / "sc.toml"
    path.write_text("seed = 1\n")
    args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}", "--open-timeout", "0.5"]
    assert main(["sim", "--scenario", str(path), *args]) == 1
    assert "workcell sim:" in capsys.readouterr().err


POST_GLIDING_INTO_THE_ARM = (
    '[[obstacle]]\nshape = "cylinder"\nname = "post"\n'
    "centre = [300.0, 250.0]\ndiameter = 60\nheight = 300\n"
    '[[event]]\nt_s = 0.3\nmove = "post"\nby_mm = [0.0, -250.0]\nduration_s = 0.5\n'
)
"""A tall post pushed onto the parked arm's forearm (it lies along +X): a contact at ~0.7 s."""


async def test_contacts_are_in_the_file_before_their_sim_event_even_after_kill_9(
    tcp_port: int, tmp_path: Path
) -> None:
    """`--contacts FILE`: each contact is appended (flushed) before its SIM-EVENT goes out,
    so once the event is heard the file holds it, and a kill -9 right then loses nothing."""
    path, contacts = tmp_path / "sc.toml", tmp_path / "contacts.jsonl"
    path.write_text(QUIET + POST_GLIDING_INTO_THE_ARM)
    bus_args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{tcp_port}"]
    async with (
        router(tcp_port),
        ZenohTransport("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as t,
    ):
        operator = Bus(t, party="operator")
        async with (
            operator.subscribe(Code.SIM_EVENT, sender="sim") as events,
            sim_process(
                ["--scenario", str(path), "--contacts", str(contacts), *bus_args],
                tmp_path / "sim.log",
            ) as proc,
        ):
            async with asyncio.timeout(TIMEOUT_S):
                while True:
                    event = (await anext(events)).message
                    assert isinstance(event, SimEvent)
                    if event.kind == "collision":
                        break
            proc.kill()
            assert await asyncio.wait_for(proc.wait(), TIMEOUT_S) == -signal.SIGKILL
    records = read_contacts(contacts)
    assert records and {k: v for k, v in records[0].items() if k != "t"} == event.detail
    assert abs(records[0]["t"] - event.t) < 1.0  # real time: each is stamped when taken
    assert records[0]["obstacle"] == "post" and records[0]["depth_mm"] >= 0.0
