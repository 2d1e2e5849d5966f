"""`workcell plan`, `workcell task` and the planner configuration."""

from __future__ import annotations

import asyncio
import contextlib
import json
from pathlib import Path

import numpy as np
import pytest

from cell.collision import in_collision
from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import HalfSpace
from cell.scene import load_scene
from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import CONTENT_BLOCKED, State
from protocol.runtime import BusConfig
from protocol.transport.zenoh import ZenohTransport
from services.cli import main
from services.planner import app
from services.planner.config import PlannerConfig, load_config, parse_config
from services.planner.overseer import Overseer
from services.planner.search import Metric
from services.planner.world import WorldModel
from tests.waiting import wait_until

SCENES = Path(__file__).resolve().parents[2] / "scenes"


@pytest.fixture(autouse=True)
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WORKCELL_CACHE", str(tmp_path / "cache"))


def test_plan_json(capsys: pytest.CaptureFixture[str]) -> None:
    scene = SCENES / "s6_6_point_object.toml"
    assert main(["plan", "--scene", str(scene), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    path = np.array(doc["path"])
    assert path[0].tolist() == [30, 5, 100] and path[-1].tolist() == [140, 5, 105]
    assert doc["cost"]["l1_deg"] == pytest.approx(np.abs(np.diff(path, axis=0)).sum())
    assert doc["cost"]["max_joint_deg"] == pytest.approx(
        np.abs(np.diff(path, axis=0)).max(axis=1).sum()
    )
    assert doc["motion_time_s"] > 0
    assert {"cspace_ms", "search_ms", "smoothing_ms"} <= set(doc["timings_ms"])
    t = np.linspace(0, 1, 400)[:, None]
    dense = np.vstack([a + t * (b - a) for a, b in zip(path[:-1], path[1:], strict=True)])
    assert not in_collision(dense, (*load_scene(scene).obstacles, HalfSpace())).any()


def test_plan_text_local_and_from_to(capsys: pytest.CaptureFixture[str]) -> None:
    scene = SCENES / "two_obstacles.toml"
    assert (
        main(
            [
                "plan",
                "--scene",
                str(scene),
                "--planner",
                "local",
                "--from",
                "30,0,150",
                "--to",
                "150,0,150",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "local planner" in out and "cost: L1" in out and "C-space" in out


def test_plan_bad_input(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    scene = SCENES / "two_obstacles.toml"
    assert main(["plan", "--scene", str(scene), "--to", "0,-30,90"]) == 1
    assert "collides with bench" in capsys.readouterr().err
    assert main(["plan", "--scene", str(tmp_path / "missing.toml")]) == 2
    with pytest.raises(SystemExit):
        main(["plan", "--scene", str(scene), "--to", "1,2"])
    bad = tmp_path / "bad.toml"
    bad.write_text("[planner]\nstep_deg = 7\n")  # 7° does not divide the joint ranges
    assert main(["plan", "--scene", str(scene), "--config", str(bad)]) == 2


def test_config_parsing(tmp_path: Path) -> None:
    cfg = parse_config(
        {
            "planner": {"step_deg": 1.0, "metric": "time"},
            "peaks": {"level_a": 2.0},
            "timing": {"speed_deg_s": [50, 50, 90]},
        }
    )
    assert cfg.step_deg == 1.0 and cfg.metric is Metric.TIME and cfg.peaks.level_a == 2.0
    assert cfg.timing.speed_deg_s == (50, 50, 90)
    with pytest.raises(ValueError, match=r"\[planner.peaks\] unknown key\(s\) 'levl_a'"):
        parse_config({"peaks": {"levl_a": 2.0}})
    with pytest.raises(ValueError, match="unknown table"):
        parse_config({"plannr": {}})
    with pytest.raises(ValueError, match="planner.planner must be one of"):
        parse_config({"planner": {"planner": "rrt"}})
    home = parse_config({"planner": {"go_home": False, "home_deg": [10, 0, 180]}})
    assert not home.go_home and home.home_deg == (10, 0, 180)
    with pytest.raises(ValueError, match="home_deg must be 3 angles in the joint limits"):
        parse_config({"planner": {"home_deg": [0, 0, 200]}})
    f = tmp_path / "p.toml"
    f.write_text("[planner]\nintermediate_step_deg = 2.5\n")
    assert load_config(f).intermediate_step_deg == 2.5
    assert load_config(None) == PlannerConfig()


async def test_task_command_against_the_daemon(
    tcp_port: int, capsys: pytest.CaptureFixture[str], overseers: list[Overseer]
) -> None:
    grid = JointGrid(5.0)
    world = WorldModel.static_only(grid, blocked_units([HalfSpace()], grid))
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    cfg = PlannerConfig(bus=BusConfig(mode="client", connect=(endpoint,)))
    bus_args = ["--mode", "client", "--connect", endpoint]
    async with ZenohTransport("router", listen=[endpoint]):
        daemon = asyncio.create_task(app.run(cfg, world), name="test.planner")
        try:
            async with ZenohTransport("client", connect=[endpoint]) as t:
                controller, vision = Bus(t, party="controller"), Bus(t, party="vision")
                await controller.wait_matched("planner", Code.STATE, 10.0)
                await vision.wait_matched("planner", Code.START_OF_FILE, 10.0)
                await vision.send_transfer("planner", CONTENT_BLOCKED, b"")  # all clear
                await controller.send(
                    "planner",
                    State(0.0, (0.0, 0.0, 180.0), (0.0, 0.0, 180.0), (0, 0, 0), "idle-task", 0, 0),
                )
                (overseer,) = overseers
                await wait_until(
                    lambda: overseer.stats.worlds == 1 and overseer.current_deg is not None,
                    what="the planner has its world and the arm's state",
                )
                rc = await asyncio.to_thread(
                    main,
                    [
                        "task",
                        "--goal",
                        "90,20,150",
                        "--via",
                        "45,10,160",
                        "--vital",
                        "0,1",
                        "--id",
                        "5",
                        *bus_args,
                    ],
                )
                out = capsys.readouterr().out
                assert rc == 0, out
                assert "task 5: planned" in out and "90.00" in out
                rc = await asyncio.to_thread(
                    main, ["task", "--goal", "0,-30,90", "--id", "6", *bus_args]
                )
                assert rc == 1 and "refused" in capsys.readouterr().out
        finally:
            daemon.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await daemon
    rc = await asyncio.to_thread(
        main,
        ["task", "--goal", "90,20,150", "--timeout", "0.5", "--open-timeout", "0.5", *bus_args],
    )
    assert rc == 3  # nobody there: a clear error, not a hang
