"""sim.scenario: the shipped scenarios, timeline queries, and bad input."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.obstacles import Box, Cylinder, Polyhedron
from protocol.messages import Task
from sim.cli import main
from sim.params import FrictionParams, PlantParams
from sim.scenario import (
    Scenario,
    load_scenario,
    obstacle_detail,
    parse_scenario,
    settings_toml,
)

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


def test_the_required_scenarios_ship() -> None:
    names = {load_scenario(p).name for p in SCENARIOS}
    assert {"demo-beer-can", "two-obstacles", "moving-obstacle"} <= names
    assert any(n.startswith("unknown-") for n in names)


def test_demo_follows_section_6_6() -> None:
    sc = load_scenario(ROOT / "scenarios" / "demo_beer_can.toml")
    assert sc.obstacles_at(0.0) == ()
    (can,) = sc.obstacles_at(10.0)
    assert isinstance(can, Cylinder) and can.axis == "z"
    assert (can.diameter_mm, can.height_mm, can.centre_mm) == (60.0, 140.0, (0.0, 310.0))
    assert sc.camera.calibration.covers_xy(np.array(can.footprint_xy())).all()
    ((at_s, task),) = sc.task_messages
    assert isinstance(task, Task) and task.task_id == 1 and at_s < sc.events[0].t_s
    assert task.via_deg[0][0] == 30.0 and task.goal_deg[0] == 150.0
    assert sc.obstacles_at(50.0) == ()


DOC: dict[str, Any] = tomllib.loads(
    """
seed = 9
[camera]
width_px = 512
height_px = 320
fps = 10
noise = { sensor_sigma = 1.5 }
[plant]
start_deg = [10.0, 20.0, 150.0]
[[obstacle]]
shape = "box"
name = "box"
centre = [0.0, 300.0]
size = [40.0, 40.0, 40.0]
[[event]]
t_s = 1.0
add = { shape = "cylinder", name = "can", centre = [100.0, 300.0], diameter = 60.0, height = 140.0 }
[[event]]
t_s = 2.0
move = "box"
by_mm = [-100.0, 50.0]
duration_s = 4.0
[[event]]
t_s = 3.0
move = "can"
to_mm = [150.0, 250.0]
[[event]]
t_s = 7.0
remove = "can"
[[task]]
goal_deg = [150.0, 5.0, 100.0]
via_deg = [[30.0, 5.0, 100.0], [90.0, 40.0, 120.0]]
vital = [true, false, true]
repeat = 4
at_s = 0.5
"""
)


def by_name(sc: Scenario, t_s: float) -> dict[str, Any]:
    return {o.name: o for o in sc.obstacles_at(t_s)}


def test_timeline_queries() -> None:
    sc = parse_scenario(DOC)
    assert list(by_name(sc, 0.0)) == ["box"]
    assert set(by_name(sc, 1.0)) == {"box", "can"}  # an event at exactly t is applied
    assert by_name(sc, 2.0)["box"].centre_mm == (0.0, 300.0)
    assert by_name(sc, 4.0)["box"].centre_mm == pytest.approx((-50.0, 325.0))  # half-way
    assert by_name(sc, 6.0)["box"].centre_mm == pytest.approx((-100.0, 350.0))
    assert by_name(sc, 100.0)["box"].centre_mm == pytest.approx((-100.0, 350.0))
    assert by_name(sc, 3.0)["can"].centre_mm == pytest.approx((150.0, 250.0))
    assert set(by_name(sc, 7.0)) == {"box"}
    assert sc.moving_at(3.0) and not sc.moving_at(6.5)
    assert [e.action for e in sc.events_between(1.0, 3.0)] == ["move", "move"]
    assert [e.action for e in sc.events_between(0.0, 1.0)] == ["add"]


def test_settings_and_tasks() -> None:
    sc = parse_scenario(DOC)
    assert sc.seed == 9 and sc.camera.fps == 10.0 and sc.camera.noise.sensor_sigma == 1.5
    assert (sc.camera.calibration.width_px, sc.camera.calibration.height_px) == (512, 320)
    assert sc.camera.calibration.field_mm == pytest.approx((473.6, 248.0))
    assert sc.plant.start_deg == (10.0, 20.0, 150.0)
    ((at_s, task),) = sc.task_messages
    assert at_s == 0.5 and task.repeat == 4 and task.vital == (True, False, True)
    assert task.via_deg == ((30.0, 5.0, 100.0), (90.0, 40.0, 120.0))


def test_obstacle_detail_is_plain_data() -> None:
    import msgpack

    prism = Polyhedron(vertices_mm=((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)), name="p")
    for o in (prism, Box(centre_mm=(1.0, 2.0), size_mm=(3.0, 4.0, 5.0), name="b")):
        d = obstacle_detail(o)
        assert msgpack.unpackb(msgpack.packb(d)) == d
    assert obstacle_detail(prism)["type"] == "polyhedron"


def with_changes(path: str, value: Any) -> dict[str, Any]:
    """DOC with one entry replaced; path like "event.1.move" (lists by index)."""
    import copy

    doc = copy.deepcopy(DOC)
    *parents, last = path.split(".")
    node: Any = doc
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if value is KeyError:
        del node[int(last) if isinstance(node, list) else last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return doc


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        ("bogus", 1, "unknown field"),
        ("seed", -1, "seed"),
        ("seed", 1.5, "seed"),
        ("place_clearance_mm", -1.0, "place_clearance_mm.*>= 0"),
        ("camera.fps", 0, r"fps.*> 0"),
        ("camera.width_px", 0, "resolution"),
        ("camera.noise", {"sensor_sigma": -1.0}, "sensor_sigma"),
        ("camera.noise", {"glare": 1.0}, "glare"),
        ("plant", {"start_deg": [0, 0, 500]}, "plant"),
        ("plant", {"warp_drive": 1}, "warp_drive"),
        ("obstacle.0.size", [40.0, -1.0, 40.0], "obstacle"),
        ("event.0.t_s", KeyError, "needs t_s"),
        ("event.0.t_s", 5.0, "sort the events"),
        (
            "event.0.add",
            {"shape": "cylinder", "centre": [0.0, 300.0], "diameter": 10.0, "height": 5.0},
            "needs a name",
        ),
        (
            "event.0.add",
            {"shape": "box", "name": "box", "centre": [0.0, 300.0], "size": [1.0, 1.0, 1.0]},
            "already on the bench",
        ),
        ("event.0.add", {"shape": "teapot", "name": "t"}, "event"),
        ("event.1.move", "ghost", "no obstacle named 'ghost'"),
        ("event.1.by_mm", [1.0], r"\[x, y\]"),
        ("event.1.duration_s", -1.0, "duration_s"),
        ("event.2.by_mm", [1.0, 2.0], "exactly one of to_mm"),
        ("event.2.move", "box", "still moving"),
        ("event.3.duration_s", 1.0, "only apply to a move"),
        ("event.3", {"t_s": 7.0}, "exactly one of"),
        ("task.0.goal_deg", [0.0, 0.0, 0.0], "outside the joint limits"),
        ("task.0.goal_deg", KeyError, "needs goal_deg"),
        ("task.0.vital", [True], "one per move"),
        ("task.0.repeat", 0, "repeat"),
        ("task.0.via_deg", [[1, 2]], r"via_deg\[0\]"),
    ],
)
def test_bad_input_raises_a_clear_value_error(path: str, value: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_scenario(with_changes(path, value))


def test_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = [")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_scenario(bad)
    missing = tmp_path / "scene-ref.toml"
    missing.write_text('scene = "nowhere.toml"\n')
    with pytest.raises(ValueError, match="cannot load"):
        load_scenario(missing)
    with pytest.raises(ValueError, match=r"bad\.toml"):
        bad.write_text("seed = -3\n")
        load_scenario(bad)


def test_a_scenario_can_start_from_a_scene_file(tmp_path: Path) -> None:
    scene = ROOT / "scenes" / "two_obstacles.toml"
    doc = tmp_path / "sc.toml"
    doc.write_text(
        f'scene = "{scene}"\n[[event]]\nt_s = 2.0\nmove = "beer can upright"\nby_mm = [10.0, 0.0]\n'
    )
    sc = load_scenario(doc)
    names = [o.name for o in sc.obstacles_at(0.0)]
    assert names == ["matchbox flat", "beer can upright"]
    assert sc.obstacles_at(3.0)[1].centre_mm == (-140.0, 230.0)  # type: ignore[union-attr]
    # A relative path is looked up next to the scenario.
    (tmp_path / "scene.toml").write_text(scene.read_text())
    doc.write_text('scene = "scene.toml"\n')
    assert len(load_scenario(doc).initial) == 2


def test_bench_and_slices_cannot_move() -> None:
    from cell.obstacles import HalfSpace, Slice
    from sim.scenario import translate_xy

    with pytest.raises(ValueError, match="cannot be moved"):
        translate_xy(Slice(60.0, 100.0, 200.0, 300.0, 100.0, name="s"), (1.0, 0.0))
    with pytest.raises(ValueError, match="cannot be moved"):
        translate_xy(HalfSpace(), (1.0, 0.0))


def _settings_of(scenario: Scenario) -> Scenario:
    """`scenario` without its bench and tasks: what `settings_toml` writes."""
    return dataclasses.replace(scenario, initial=(), events=(), tasks=())


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_printed_settings_read_back_equal(path: Path, tmp_path: Path) -> None:
    scenario = load_scenario(path)
    printed = tmp_path / "printed.toml"
    printed.write_text(settings_toml(scenario))
    assert load_scenario(printed) == _settings_of(scenario)


def test_every_setting_round_trips(tmp_path: Path) -> None:
    friction = FrictionParams(static_nm=3.0, coulomb_nm=1.0, viscous_nm_s_per_rad=0.1)
    plant = PlantParams(friction=(friction, friction, friction), start_deg=(10.0, 20.0, 170.0))
    scenario = dataclasses.replace(
        parse_scenario({"camera": {"width_px": 128, "height_px": 80, "noise": {"gradient": 0.0}}}),
        plant=plant,
        seed=9,
        duration_s=12.5,
        name="all",
        description="every setting",
        place_clearance_mm=0.0,
    )
    assert parse_scenario(tomllib.loads(settings_toml(scenario))) == scenario


def test_sim_print_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--print-config"]) == 0
    assert parse_scenario(tomllib.loads(capsys.readouterr().out)) == parse_scenario({})
    path = ROOT / "scenarios" / "two_obstacles.toml"
    assert main(["sim", "--scenario", str(path), "--print-config"]) == 0
    printed = parse_scenario(tomllib.loads(capsys.readouterr().out))
    assert printed == _settings_of(load_scenario(path))
