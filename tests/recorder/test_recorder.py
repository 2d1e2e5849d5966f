"""`workcell record` / `workcell replay` on a real, guarded Zenoh router (the generated ACL,
every party logged in with the cell's credentials): what a recording holds, a recorded
world replayed into a fresh planner, and bad input."""

from __future__ import annotations

import asyncio
import io
import json
import signal
import time
from contextlib import AsyncExitStack
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cell.cspace import blocked_units
from cell.obstacles import Sphere
from protocol.bus import Bus
from protocol.codec import encode
from protocol.codes import Code
from protocol.keys import key as wire_key
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    EnvironmentChanged,
    Frame,
    Message,
    SimEvent,
    State,
    Task,
)
from protocol.runtime import open_bus
from protocol.transfer import Locus, LocusMove, encode_blocked, encode_locus
from services.cli import main as workcell
from services.planner.config import PlannerConfig
from services.recorder.offline import report_from
from services.recorder.record import (
    RecordingWriter,
    recording,
)
from services.recorder.replay import BadRecording, Recording, replay
from services.recorder.schemas import DERIVED, KIND, WIRE, WIRE_ENCODING
from tests.processes import workcell_process
from tests.recorder.helpers import (
    GRID,
    TIMEOUT_S,
    guarded_router,
    planner_up,
    recorder,
    start_planner,
    until,
)

CELL = "rec"


def frame(seq: int) -> Frame:
    image = np.full((16, 24), 200, np.uint8)
    image[4:8, 6:12] = 10
    return Frame(seq, time.time(), 24, 16, "gray8", image.tobytes())


def state(t: float) -> State:
    q = (60.0, 10.0, 150.0)
    return State(t, q, q, (128, 128, 128), "idle-task", 0, 0)


async def test_a_recording_has_every_key_with_its_schema_and_count(
    tcp_port: int, tmp_path: Path
) -> None:
    path = tmp_path / "run.mcap"
    world = blocked_units([Sphere((0.0, 300.0, 0.0), 60.0)], GRID)
    locus = Locus(7, (LocusMove((10.0, 20.0, 120.0)), LocusMove((30.0, 20.0, 120.0))), task_id=3)
    sent: dict[str, list[bytes]] = {}
    async with guarded_router(tcp_port, CELL) as config, AsyncExitStack() as stack:
        sink = await stack.enter_async_context(recorder(config, path))
        vision, controller, sim, planner = [
            await stack.enter_async_context(open_bus(config, party))
            for party in ("vision", "controller", "sim", "planner")
        ]
        await stack.enter_async_context(vision.announce())
        await vision.wait_matched("planner", Code.ENVIRONMENT_CHANGED, TIMEOUT_S)

        async def send(bus: Bus, recipient: str, *msgs: Message) -> None:
            for msg in msgs:
                await bus.send(recipient, msg)
                k = wire_key(CELL, bus.party, recipient, msg.code)
                sent.setdefault(k, []).append(encode(msg))

        await send(vision, "planner", EnvironmentChanged(1, "appeared", time.time()))
        await vision.send_transfer("planner", CONTENT_BLOCKED, encode_blocked(5.0, world))
        await send(controller, "planner", state(time.time()), state(time.time() + 0.01))
        await send(sim, "vision", frame(1), frame(2), frame(3))
        detail: dict[str, object] = {
            "name": "can",
            "obstacle": {"type": "cylinder", "height_mm": float("inf")},
        }
        await send(sim, "operator", SimEvent(time.time(), "obstacle-added", detail))
        await planner.send_transfer("controller", CONTENT_TRAJECTORY, encode_locus(locus))
        expected_wire = sum(map(len, sent.values())) + 3 + 3  # two transfers: SOF, chunk, EOF
        await until(lambda: sink.stats.messages >= expected_wire, "the recorder")
        await until(lambda: f"/{CELL}/alive" in sink.stats.per_view, "vision's token")

    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        for key, payloads in sent.items():
            channel = channels[key]
            assert channel.message_encoding == WIRE_ENCODING and channel.metadata[KIND] == WIRE
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema" and schema.name.startswith("workcell.")
            assert json.loads(schema.data)["properties"]["c"]["const"] == key.rsplit("/", 1)[1]
            assert counts[channel.id] == len(payloads), key
        for code in ("start-of-file", "blocked", "end-of-file"):
            assert counts[channels[f"workcell/{CELL}/vision/planner/{code}"].id] == 1
        for code in ("start-of-file", "trajectory", "end-of-file"):
            assert counts[channels[f"workcell/{CELL}/planner/controller/{code}"].id] == 1
        # Byte-exact: the payloads as they travelled, in order; STATE keeps its own time.
        for key, payloads in sent.items():
            recorded = [m.data for _, _, m in reader.iter_messages(topics=[key])]
            assert recorded == payloads, key
        (_, _, first_state), *_ = reader.iter_messages(
            topics=[f"workcell/{CELL}/controller/planner/state"]
        )
        assert first_state.publish_time != first_state.log_time
        # The derived views, with the schemas a viewer knows.
        derived = {
            topic: summary.schemas[c.schema_id].name
            for topic, c in channels.items()
            if c.metadata[KIND] == DERIVED
        }
        assert derived == {
            f"/{CELL}/camera/image": "foxglove.RawImage",
            f"/{CELL}/arm/joint_state": "workcell.JointState",
            f"/{CELL}/vision/world": "workcell.World",
            f"/{CELL}/vision/events": "workcell.Event",
            f"/{CELL}/sim/events": "workcell.Event",
            f"/{CELL}/planner/path": "workcell.Path",
            f"/{CELL}/alive": "workcell.Event",
        }
        views = {
            channel.topic: json.loads(message.data)
            for _, channel, message in reader.iter_messages(topics=list(derived))
        }
        assert views[f"/{CELL}/camera/image"]["width"] == 24
        assert views[f"/{CELL}/camera/image"]["encoding"] == "mono8"
        assert views[f"/{CELL}/arm/joint_state"]["position_deg"] == [60.0, 10.0, 150.0]
        assert views[f"/{CELL}/vision/world"]["blocked_units"] == int(world.sum())
        assert views[f"/{CELL}/planner/path"]["moves_deg"] == [[10, 20, 120], [30, 20, 120]]
        assert views[f"/{CELL}/planner/path"]["vital"] == [True, True]
        assert views[f"/{CELL}/sim/events"]["detail"]["obstacle"]["height_mm"] == "inf"


async def test_workcell_record_finishes_the_file_on_sigterm_and_at_its_duration(
    tcp_port: int, tmp_path: Path
) -> None:
    async with guarded_router(tcp_port, CELL) as config:
        bus_args = ["--connect", config.connect[0], "--cell", CELL]
        for stop in ("sigterm", "duration"):
            path = tmp_path / f"{stop}.mcap"
            args = ["--out", str(path), *bus_args]
            args += ["--duration", "1"] if stop == "duration" else []
            async with workcell_process("record", args, tmp_path / f"{stop}.log") as proc:
                assert proc.stdout is not None
                async with asyncio.timeout(TIMEOUT_S):
                    line = (await proc.stdout.readline()).decode()
                    assert line.startswith(f"recording workcell/{CELL}/** to "), line
                    if stop == "sigterm":
                        proc.send_signal(signal.SIGTERM)
                    assert await proc.wait() == 0, (tmp_path / f"{stop}.log").read_text()
                    assert (await proc.stdout.read()).decode().startswith("recorded ")
            recording_ = await asyncio.to_thread(Recording, path)  # finished: it has a summary
            recording_.close()


async def test_replayed_vision_gives_a_fresh_planner_the_same_world_models(
    tcp_port: int, tmp_path: Path
) -> None:
    path = tmp_path / "run.mcap"
    worlds = [
        blocked_units([Sphere((0.0, 210.0, 50.0), 0.0)], GRID),
        blocked_units([Sphere((0.0, 300.0, 0.0), 60.0)], GRID),
        None,  # all clear: SOF straight after EOF
    ]
    cfg = PlannerConfig()
    async with guarded_router(tcp_port, CELL) as config:
        # The live run: vision's transfers and ENVIRONMENT-CHANGED reach planner A, and the
        # controller's STATE goes by, all recorded.
        async with (
            recorder(config, path) as sink,
            open_bus(config, "planner") as planner_bus,
            open_bus(config, "vision") as vision,
            open_bus(config, "controller") as controller,
            asyncio.TaskGroup() as tg,
        ):
            live, loops = start_planner(cfg, planner_bus, tg)
            await planner_up(config)
            for n, units in enumerate(worlds, 1):
                if n > 1:
                    await vision.send("planner", EnvironmentChanged(n, "moved", time.time()))
                body = b"" if units is None else encode_blocked(GRID.step_deg, units)
                await vision.send_transfer("planner", CONTENT_BLOCKED, body)
                await controller.send("planner", state(time.time()))
                await until(lambda: live.stats.worlds == n, f"planner A's world {n}")  # noqa: B023
            vision_messages = 2 + 3 + 3 + 2  # two ENVIRONMENT-CHANGED, two transfers, an empty one
            await until(lambda: sink.stats.messages >= vision_messages + 3, "the recorder")
            for loop in loops:
                loop.cancel()
        assert live.stats.worlds == len(worlds) and not live.stats.rejected

        # The replay: only vision's messages, into a fresh planner B.
        async with (
            open_bus(config, "planner") as planner_bus,
            asyncio.TaskGroup() as tg,
        ):
            fresh, loops = start_planner(cfg, planner_bus, tg)
            await planner_up(config)
            stats = await replay(config, path, speed=4.0, only=frozenset({"vision"}))
            assert stats.sent == {"vision": vision_messages} and not stats.unmatched
            await until(lambda: fresh.stats.worlds == live.stats.worlds, "planner B's worlds")
            for loop in loops:
                loop.cancel()
        assert not fresh.stats.rejected
        assert fresh.world.version == live.world.version
        assert np.array_equal(fresh.world.dynamic_blocked, live.world.dynamic_blocked)


async def test_a_replayed_run_gives_a_fresh_planner_the_same_plans_and_replans(
    tcp_port: int, tmp_path: Path
) -> None:
    """Vision's worlds, the controller's STATE and the operator's TASK, recorded, replayed
    (at half speed: the fresh planner gets at least the time the first one took) into a
    fresh planner: the same worlds, and the task planned in the same final world."""
    path = tmp_path / "run.mcap"
    first = blocked_units([Sphere((0.0, 210.0, 50.0), 0.0)], GRID)
    second = blocked_units([Sphere((0.0, 300.0, 0.0), 60.0)], GRID)
    start = (30.0, 5.0, 100.0)
    cfg = PlannerConfig()
    parties = ("vision", "controller", "operator")
    async with guarded_router(tcp_port, CELL) as config:
        async with (
            recorder(config, path) as sink,
            open_bus(config, "planner") as planner_bus,
            AsyncExitStack() as stack,
            asyncio.TaskGroup() as tg,
        ):
            vision, controller, operator = [
                await stack.enter_async_context(open_bus(config, p)) for p in parties
            ]
            live, loops = start_planner(cfg, planner_bus, tg)
            await planner_up(config)
            await controller.send("planner", State(0.0, start, start, (0, 0, 0), "idle-task", 0, 0))
            await vision.send_transfer("planner", CONTENT_BLOCKED, encode_blocked(5.0, first))
            await until(
                lambda: live.stats.worlds == 1 and live.current_deg is not None, "A's world"
            )
            await operator.send("planner", Task(41, (140.0, 5.0, 105.0)))
            await until(lambda: live.stats.loci == 1, "A's plan")
            await vision.send("planner", EnvironmentChanged(1, "moved", time.time()))
            await vision.send_transfer("planner", CONTENT_BLOCKED, encode_blocked(5.0, second))
            await until(lambda: live.stats.loci == 2, "A's re-plan")
            await vision.send_transfer("planner", CONTENT_BLOCKED, b"")  # all clear
            await until(lambda: live.stats.loci == 3, "A's second re-plan")
            wanted = 1 + 1 + 3 + 1 + 3 + 2  # STATE, TASK, ENVIRONMENT-CHANGED, three transfers
            await until(lambda: sink.stats.messages >= wanted, "the recorder")
            for loop in loops:
                loop.cancel()
        assert (live.stats.worlds, live.stats.plans, live.stats.loci) == (3, 3, 3)
        # `workcell report` from the recording: the re-plan the ENVIRONMENT-CHANGED opened is
        # answered by locus 2, the first sent after vision's new world.
        report, _ = report_from(path)
        assert [(r["reason"], r["new_path_id"]) for r in report["replans"]] == [("moved", 2)]
        assert [(r["task_id"], r["ok"]) for r in report["task_results"]] == [(41, True)]

        async with (
            open_bus(config, "planner") as planner_bus,
            asyncio.TaskGroup() as tg,
        ):
            fresh, loops = start_planner(cfg, planner_bus, tg)
            await planner_up(config)
            stats = await replay(config, path, speed=0.5, only=frozenset(parties))
            assert stats.sent == {"vision": 9, "controller": 1, "operator": 1}
            await until(
                lambda: (
                    fresh.stats.worlds == live.stats.worlds
                    and fresh.active is not None
                    and fresh.active.world_version == fresh.world.version
                ),
                "B's worlds, and its plan in the last of them",
            )
            for loop in loops:
                loop.cancel()
        # The same world models, and the same task planned in the same final world.  The
        # number of loci may be fewer: a world that arrives while a plan is being made is
        # planned in at once (one plan instead of a plan and a re-plan), and how the replayed
        # messages interleave with B's planning depends on the machine's load.
        assert fresh.stats.worlds == live.stats.worlds == 3
        assert np.array_equal(fresh.world.dynamic_blocked, live.world.dynamic_blocked)
        assert fresh.active is not None and live.active is not None
        assert fresh.active.task == live.active.task
        assert 1 <= fresh.stats.loci <= live.stats.loci


def test_a_truncated_or_garbage_recording_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.mcap"
    asyncio.run(_record_nothing(good))
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(good.read_bytes()[:-40])
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    for bad in (truncated, garbage, tmp_path / "missing.mcap"):
        with pytest.raises((BadRecording, OSError)):
            Recording(bad)
        for command in (["replay", str(bad), "--connect", "tcp/127.0.0.1:9"], ["report", str(bad)]):
            assert workcell(command) == 1
            err = capsys.readouterr().err
            assert err.startswith(f"workcell {command[0]}: ") and str(bad) in err, err
            assert err.count("\n") == 1 and "Traceback" not in err, err
    for speed in ("0", "-1", "nan"):
        with pytest.raises(SystemExit) as exit_:
            workcell(["replay", str(good), "--speed", speed])
        assert exit_.value.code == 2
        assert "--speed: must be > 0" in capsys.readouterr().err
    assert workcell(["replay", str(good), "--only", "vision,nobody"]) == 1
    assert "nobody unknown" in capsys.readouterr().err
    # `up --record` into a directory that is not there: said at once, nothing started.
    assert workcell(["up", "--record", str(tmp_path / "no" / "run.mcap")]) == 2
    assert not (tmp_path / "no").exists()


async def _record_nothing(path: Path) -> None:
    async with recording(path, CELL):
        pass


def test_a_payload_that_does_not_decode_is_recorded_as_it_came_and_counted() -> None:
    stream = io.BytesIO()
    writer = RecordingWriter(stream, CELL)
    good = encode(state(time.time()))
    key = wire_key(CELL, "controller", "planner", Code.STATE)
    writer.write_wire(key, b"\xc1 not msgpack", 1_000)
    writer.write_wire(key, good, 2_000)
    writer.write_wire("workcell/other/thing", b"?", 3_000)  # not a workcell key: schemaless
    writer.finish()
    assert writer.stats.undecodable == 1 and writer.stats.messages == 3
    assert writer.stats.per_view == {f"/{CELL}/arm/joint_state": 1}  # the good one's view only
    stream.seek(0)
    reader = make_reader(stream)
    recorded = [(c.topic, m.data, s.name if s else None) for s, c, m in reader.iter_messages()]
    assert recorded[:2] == [
        (key, b"\xc1 not msgpack", "workcell.State"),
        (key, good, "workcell.State"),
    ]
    assert ("workcell/other/thing", b"?", None) in recorded
