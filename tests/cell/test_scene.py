"""Scene files: every shipped scene loads and lies under the camera; bad input is named."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cell.camera import CameraCalibration
from cell.obstacles import Box, Cylinder, Slice, Sphere
from cell.scene import load_scene, parse_scene

SCENES = sorted(
    p
    for p in (Path(__file__).resolve().parents[2] / "scenes").rglob("*.toml")
    if "static" not in p.parts
)


def test_there_are_shipped_scenes() -> None:
    assert len(SCENES) >= 37


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_shipped_scene_loads_and_is_under_the_camera(path: Path) -> None:
    scene = load_scene(path)
    assert scene.obstacles
    cam = CameraCalibration()
    for obstacle in scene.obstacles:
        assert cam.covers_xy(obstacle.footprint_xy(64)).all(), obstacle


def test_fig4_5_and_point_object() -> None:
    root = Path(__file__).resolve().parents[2] / "scenes"
    can = load_scene(root / "fig4_5_upright_cylinder.toml").obstacles[0]
    assert can == Cylinder((0.0, 310.0), 60.0, 140.0, name="beer can upright")
    point = load_scene(root / "s6_6_point_object.toml")
    assert point.obstacles[0] == Sphere((0.0, 210.0, 50.0), 0.0, name="point object")
    assert point.task is not None and point.task.start_deg == (30.0, 5.0, 100.0)


def test_all_shapes_parse() -> None:
    scene = parse_scene(
        {
            "obstacle": [
                {"shape": "cylinder", "centre": [0, 300], "diameter": 60, "height": math.inf},
                {
                    "shape": "cylinder",
                    "centre": [0, 300],
                    "diameter": 60,
                    "height": 140,
                    "axis": "y",
                },
                {"shape": "box", "centre": [0, 300], "size": [1, 2, 3], "yaw": 10},
                {"shape": "sphere", "centre": [0, 300, 5], "radius": 4},
                {"shape": "polyhedron", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]},
                {"shape": "slice", "t1": [60, 100], "d": [200, 300], "height": "unknown"},
            ],
            "task": {"start": [0, 0, 180], "goal": [90, 10, 120], "via": [[45, 10, 150]]},
        }
    )
    kinds = [type(o) for o in scene.obstacles]
    assert kinds[2] is Box and kinds[5] is Slice
    assert math.isinf(scene.obstacles[0].height_mm)  # type: ignore[union-attr]
    assert scene.task is not None and scene.task.via_deg == ((45.0, 10.0, 150.0),)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"obstacle": [{"shape": "cone"}]}, r"obstacle\[0\]: field 'shape' must be one of"),
        (
            {"obstacle": [{"shape": "box", "centre": [0, 1]}]},
            r"obstacle\[0\] \(box\): missing field 'size'",
        ),
        (
            {"obstacle": [{"shape": "box", "centre": [0], "size": [1, 1, 1]}]},
            r"field 'centre' must be a list of 2",
        ),
        (
            {"obstacle": [{"shape": "sphere", "centre": [0, 1, 2], "radius": "big"}]},
            r"field 'radius' must be a number",
        ),
        (
            {"obstacle": [{"shape": "sphere", "centre": [0, 1, 2], "radius": 1, "colour": 3}]},
            r"unknown field\(s\) 'colour'",
        ),
        (
            {"obstacle": [{"shape": "cylinder", "centre": [0, 1], "diameter": -1, "height": 1}]},
            r"\(cylinder\): cylinder diameter_mm",
        ),
        (
            {
                "obstacle": [
                    {
                        "shape": "cylinder",
                        "centre": [0, 1],
                        "diameter": 1,
                        "height": math.inf,
                        "axis": "x",
                    }
                ]
            },
            r"unknown height",
        ),
        (
            {"task": {"start": [0, 0, 180], "goal": [0, 0, 200]}},
            r"\[task\]: field 'goal' .* outside the joint limits",
        ),
        ({"task": {"start": [0, 0, 180]}}, r"\[task\]: missing field 'goal'"),
        ({"obstacles": []}, r"unknown table\(s\) 'obstacles'"),
        ({"obstacle": {"shape": "box"}}, r"array of tables"),
    ],
)
def test_bad_scene_is_named(data: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_scene(data)


def test_bad_file_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[obstacle]\n")
    with pytest.raises(ValueError, match="bad.toml"):
        load_scene(bad)
