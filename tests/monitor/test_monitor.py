"""The monitor's state and the JSON it pushes, fed with real messages on the memory transport.

Each test puts the monitor (`run_monitor`, the same tasks `workcell monitor` runs) on a
`memory://` hub with the parties' own buses, sends what the daemons send (STATE, the
sim's SIM-EVENTs and frames, the planner's trajectory transfer, vision's BLOCKED transfer),
and reads what the page would get: the WebSocket feed and `/state.json`.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import aiohttp
import cv2
import numpy as np
import pytest
from aiohttp import WSMsgType

from cell.camera import CameraCalibration
from cell.grid import JointGrid
from cell.obstacles import Cylinder
from cell.robot import elbow_and_foretip
from protocol.bus import Bus
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    EndOfFile,
    EnvironmentChanged,
    Frame,
    MoveFlags,
    SimEvent,
    StartOfFile,
    State,
)
from protocol.transfer import Locus, LocusMove, encode_blocked, encode_locus
from protocol.transport.memory import MemoryTransport
from services.monitor import DEFAULT_PORT
from services.monitor.app import MonitorOptions, run_monitor
from services.monitor.state import MonitorState
from sim.scenario import obstacle_detail

CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="beer-can")
_hubs = itertools.count()


@dataclass
class Rig:
    """The monitor on a memory hub, the parties' buses, and the page's URL."""

    state: MonitorState
    url: str
    buses: dict[str, Bus]
    http: aiohttp.ClientSession

    async def until(self, check: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
        """Wait until `check()` holds, re-checked at every render the page is pushed."""
        try:
            async with (
                asyncio.timeout(timeout_s),
                self.http.ws_connect(self.url.replace("http", "ws") + "ws") as page,
            ):
                while not check():
                    if (await page.receive()).type not in (WSMsgType.TEXT, WSMsgType.BINARY):
                        raise AssertionError(f"{what}: the feed closed")
        except TimeoutError:
            raise AssertionError(f"{what}: not within {timeout_s:g} s") from None

    async def snapshot(self) -> dict[str, Any]:
        async with asyncio.timeout(5), self.http.get(self.url + "state.json") as reply:
            assert reply.status == 200
            data: dict[str, Any] = await reply.json()
            return data


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    hub = f"monitor-test-{next(_hubs)}"
    transports = {
        p: MemoryTransport(hub) for p in ("operator", "sim", "vision", "planner", "controller")
    }
    for t in transports.values():
        await t.open()
    buses = {p: Bus(t, cell="t", party=p) for p, t in transports.items()}
    state = MonitorState()
    ready: asyncio.Future[str] = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(
        run_monitor(
            buses["operator"], MonitorOptions(port=0, period_s=0.02), ready.set_result, state
        ),
        name="test.monitor",
    )
    try:
        async with asyncio.timeout(10):
            url = await ready
        async with aiohttp.ClientSession() as http:
            # the monitor's subscriptions are declared before `ready`: nothing sent is lost
            yield Rig(state, url, buses, http)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        for t in transports.values():
            await t.close()


def state_msg(q_deg: tuple[float, float, float], path_id: int = 0) -> State:
    return State(
        t=time.time(),
        q_deg=q_deg,
        target_deg=q_deg,
        dacs=(128, 128, 128),
        mode="following",
        path_id=path_id,
        move=0,
    )


async def test_arm_path_obstacle_and_slice_from_the_bus(rig: Rig) -> None:
    q = (40.0, 20.0, 130.0)
    await rig.buses["controller"].send("planner", state_msg(q))
    await rig.buses["sim"].send(
        "operator",
        SimEvent(
            t=1.0,
            kind="obstacle-added",
            detail={"name": "beer-can", "obstacle": obstacle_detail(CAN)},
        ),
    )
    moves = (
        LocusMove((30.0, 5.0, 100.0)),
        LocusMove((90.0, 40.0, 120.0), MoveFlags.NONE),
        LocusMove((150.0, 5.0, 100.0)),
    )
    await rig.buses["planner"].send_transfer(
        "controller", CONTENT_TRAJECTORY, encode_locus(Locus(path_id=7, moves=moves, task_id=3))
    )
    grid = JointGrid(5.0)
    units = grid.empty()
    i1 = int(grid.nearest(q)[0][0])
    units[i1, 3, 4] = units[i1 + 1, 0, 0] = True  # one in the arm's slice, one beside it
    await rig.buses["vision"].send_transfer("planner", CONTENT_BLOCKED, encode_blocked(5.0, units))

    await rig.until(
        lambda: (
            rig.state.world is not None
            and rig.state.locus_path_id == 7
            and bool(rig.state.obstacles)
            and rig.state.state is not None
        ),
        "state, obstacle, locus and BLOCKED world",
    )
    snap = await rig.snapshot()

    elbow, foretip = elbow_and_foretip(q)
    np.testing.assert_allclose(
        snap["arm"]["points_mm"], [[0, 0, 0], elbow[0], foretip[0]], atol=0.01
    )
    assert snap["arm"]["q_deg"] == list(q) and snap["arm"]["mode"] == "following"

    path = snap["path"]
    assert (path["path_id"], path["task_id"]) == (7, 3)
    assert [m["q_deg"] for m in path["moves"]] == [list(m.q_deg) for m in moves]
    assert [m["vital"] for m in path["moves"]] == [True, False, True]
    np.testing.assert_allclose(
        [m["foretip_mm"] for m in path["moves"]],
        elbow_and_foretip([m.q_deg for m in moves])[1],
        atol=0.01,
    )

    (can,) = snap["obstacles"]
    assert can["name"] == "beer-can" and can["kind"] == "cylinder"
    outline = np.asarray(can["outline_mm"])
    np.testing.assert_allclose(np.hypot(outline[:, 0], outline[:, 1] - 310.0), 30.0, atol=0.1)
    np.testing.assert_allclose(can["outline_px"], CameraCalibration().mm_to_px(outline), atol=0.1)

    sl = snap["slice"]
    assert sl["t1_deg"] == 40.0 and sl["step_deg"] == 5.0
    assert len(sl["rows"]) == grid.shape[1] and {len(r) for r in sl["rows"]} == {grid.shape[2]}
    assert [(i, j) for i, r in enumerate(sl["rows"]) for j, c in enumerate(r) if c == "1"] == [
        (3, 4)
    ]
    assert (sl["blocked_in_slice"], sl["blocked_total"]) == (1, 2)

    texts = [e["text"] for e in snap["events"]]
    assert any("trajectory locus path 7 (task 3): 3 moves" in t for t in texts)
    assert any("2 of 33611 units BLOCKED" in t for t in texts)
    assert any("obstacle-added" in t for t in texts), texts  # describe()'s line for the SIM-EVENT
    assert not any("start-of-file" in t or "  blocked " in t for t in texts)  # chunks are counted


async def test_obstacle_removed_and_all_clear_world(rig: Rig) -> None:
    detail: dict[str, object] = {"name": "beer-can", "obstacle": obstacle_detail(CAN)}
    await rig.buses["sim"].send("operator", SimEvent(t=1.0, kind="obstacle-added", detail=detail))
    await rig.until(lambda: bool(rig.state.obstacles), "the can shown")
    units = JointGrid(5.0).empty()
    units[0, 0, 0] = True
    await rig.buses["vision"].send_transfer("planner", CONTENT_BLOCKED, encode_blocked(5.0, units))
    await rig.until(lambda: rig.state.world is not None, "a BLOCKED world")

    await rig.buses["sim"].send("operator", SimEvent(t=2.0, kind="obstacle-removed", detail=detail))
    await rig.buses["vision"].send_transfer("planner", CONTENT_BLOCKED, b"")  # SOF, EOF: all clear
    await rig.until(lambda: not rig.state.obstacles and rig.state.world is None, "the can gone")
    await rig.buses["controller"].send("planner", state_msg((0.0, 0.0, 180.0)))
    await rig.until(lambda: rig.state.state is not None, "a STATE")
    snap = await rig.snapshot()
    assert snap["obstacles"] == [] and snap["slice"] is None


async def test_bad_input_is_counted_and_dropped(rig: Rig) -> None:
    good: dict[str, object] = {"name": "beer-can", "obstacle": obstacle_detail(CAN)}
    await rig.buses["sim"].send("operator", SimEvent(t=1.0, kind="obstacle-added", detail=good))
    bad_events: list[dict[str, object]] = [
        {"name": "x", "obstacle": {"type": "teapot"}},
        {"name": "beer-can", "obstacle": {**obstacle_detail(CAN), "diameter_mm": -5.0}},
        {"name": "y", "obstacle": {"type": "sphere", "radius_mm": 3.0}},  # no centre
        {"obstacle": obstacle_detail(CAN)},  # no name
    ]
    for detail in bad_events:
        await rig.buses["sim"].send(
            "operator", SimEvent(t=1.0, kind="obstacle-added", detail=detail)
        )
    # BLOCKED units of a 10° grid body that claims the 5° grid's shape cannot be placed
    await rig.buses["vision"].send_transfer(
        "planner", CONTENT_BLOCKED, encode_blocked(10.0, JointGrid(5.0).empty())
    )
    # a transfer broken off (SOF then EOF without its chunk) changes nothing either
    sent = rig.buses["planner"]
    await sent.send(
        "controller", StartOfFile(99, CONTENT_TRAJECTORY, chunks=1, size=4, digest=b"0" * 16)
    )
    await sent.send("controller", EndOfFile(99))
    await rig.until(
        lambda: rig.state.rejected.get("sim-event") == 4 and rig.state.rejected.get("blocked") == 1,
        "the bad input counted",
    )
    assert list(rig.state.obstacles) == ["beer-can"]
    assert rig.state.obstacles["beer-can"].outline_mm[0][0] == pytest.approx(30.0, abs=0.1)
    assert rig.state.world is None and rig.state.locus_moves == []
    snap = await rig.snapshot()
    assert snap["rejected"] == {"sim-event": 4, "blocked": 1}


async def test_feed_pushes_the_frame_as_png_and_the_state(rig: Rig) -> None:
    image = np.tile(np.arange(256, dtype=np.uint8), (160, 1))
    image[40:80, 100:140] = 0
    await rig.buses["sim"].send(
        "vision",
        Frame(seq=5, t=time.time(), width=256, height=160, encoding="gray8", data=image.tobytes()),
    )
    await rig.buses["vision"].send(
        "planner", EnvironmentChanged(seq=1, reason="appeared", frame_t=time.time())
    )
    await rig.until(lambda: rig.state.frame is not None, "the frame kept")
    png: bytes | None = None
    snap: dict[str, Any] = {}
    async with asyncio.timeout(10), rig.http.ws_connect(rig.url.replace("http", "ws") + "ws") as ws:
        while png is None or not snap:
            msg = await ws.receive()
            if msg.type == WSMsgType.BINARY:
                png, snap = msg.data, {}  # the snapshot of the same render follows it
            elif msg.type == WSMsgType.TEXT:
                snap = json.loads(msg.data)
            else:
                raise AssertionError(f"unexpected {msg.type}")
    assert png.startswith(b"\x89PNG")
    decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(decoded, image)
    assert snap["type"] == "state" and snap["camera"]["frame_seq"] == 5
    assert snap["camera"]["frames_seen"] == 1
    (replan,) = snap["replans"]
    assert replan["reason"] == "appeared" and replan["latency_ms"] is None  # no answer yet
    assert snap["alive"] == {"sim": False, "vision": False, "planner": False, "controller": False}


async def test_liveliness_is_shown(rig: Rig) -> None:
    async with rig.buses["planner"].announce():
        await rig.until(lambda: rig.state.alive["planner"], "the planner UP")
        snap = await rig.snapshot()
        assert snap["alive"]["planner"] is True and snap["alive"]["vision"] is False
    await rig.until(lambda: not rig.state.alive["planner"], "the planner DOWN")
    assert [e["text"] for e in rig.state.events][-2:] == ["planner is UP", "planner is DOWN"]


async def test_page_and_its_script_are_served_and_nothing_else(rig: Rig) -> None:
    async with rig.http.get(rig.url) as page:
        assert page.status == 200 and "text/html" in page.content_type
        html = await page.text()
    assert 'src="/static/monitor.js"' in html and "data-obstacles" in html
    async with rig.http.get(rig.url + "static/monitor.js") as script:
        assert script.status == 200 and "WebSocket" in await script.text()
    for path in ("static/missing.js", "static/..%2Fapp.py", "static/state.py"):
        async with rig.http.get(rig.url + path) as reply:
            assert reply.status == 404, path


def test_options_are_checked() -> None:
    with pytest.raises(ValueError, match="port"):
        MonitorOptions(port=70000)
    with pytest.raises(ValueError, match="period_s"):
        MonitorOptions(period_s=0.0)


def test_up_takes_the_monitor_port() -> None:
    from services.cellup.cli import build_parser

    assert build_parser().parse_args([]).monitor is None
    assert build_parser().parse_args(["--monitor"]).monitor == DEFAULT_PORT
    assert build_parser().parse_args(["--monitor", "9000"]).monitor == 9000
