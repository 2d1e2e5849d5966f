"""Scene files: the one TOML format for obstacles (and an optional task) used by the
simulator, the CLI and the tests.

    [[obstacle]]
    shape = "cylinder"          # "cylinder" | "box" | "sphere" | "polyhedron" | "slice"
    name = "beer can"           # optional, every shape
    centre = [0, 310]           # mm; [x, y] on the bench; [x, y, z] for a sphere
    diameter = 60
    height = 140                # inf or "unknown": unknown height (upright only)
    axis = "z"                  # optional; "x" | "y": lying on the bench

    [[obstacle]]
    shape = "box"
    centre = [0, 310]
    size = [110, 55, 35]        # dx, dy, dz (height)
    yaw = 0                     # optional, degrees about Z

    [[obstacle]]
    shape = "sphere"
    centre = [0, 210, 50]
    radius = 0                  # 0 = a point object

    [[obstacle]]
    shape = "polyhedron"
    vertices = [[x, y, z], ...] # convex hull

    [[obstacle]]
    shape = "slice"             # §4.7 similar 2-D slices
    t1 = [60, 100]              # base angle range, degrees
    d = [200, 300]              # radius range from the Z axis, mm
    height = 100

    [task]
    start = [30, 5, 100]        # joint angles, degrees
    goal = [140, 5, 105]
    via = [[90, 30, 120]]       # optional
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cell.obstacles import Box, Cylinder, Obstacle, Polyhedron, Slice, Sphere
from cell.robot import in_limits

log = logging.getLogger(__name__)

Q = tuple[float, float, float]


@dataclass(frozen=True)
class SceneTask:
    """A task: move from start to goal (through the via points), joint angles in degrees."""

    start_deg: Q
    goal_deg: Q
    via_deg: tuple[Q, ...] = ()


@dataclass(frozen=True)
class Scene:
    """Obstacles on the bench and an optional task."""

    obstacles: tuple[Obstacle, ...]
    task: SceneTask | None = None


class _Fields:
    """Reads one TOML table, naming the table and field in every error."""

    def __init__(self, where: str, table: Any) -> None:
        if not isinstance(table, Mapping):
            raise ValueError(f"{where}: expected a table, got {type(table).__name__}")
        self.where = where
        self.table = table
        self.used: set[str] = set()

    def _get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise ValueError(f"{self.where}: missing field {key!r}")
            return default
        return self.table[key]

    def number(self, key: str, default: Any = ..., allow_unknown: bool = False) -> float:
        value = self._get(key, default)
        if allow_unknown and value == "unknown":
            return math.inf
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{self.where}: field {key!r} must be a number, got {value!r}")
        if not (math.isfinite(value) or (allow_unknown and value == math.inf)):
            raise ValueError(f"{self.where}: field {key!r} must be finite, got {value!r}")
        return float(value)

    def vector(self, key: str, lengths: tuple[int, ...], default: Any = ...) -> tuple[float, ...]:
        value = self._get(key, default)
        if (
            not isinstance(value, list)
            or len(value) not in lengths
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        ):
            want = " or ".join(str(n) for n in lengths)
            raise ValueError(
                f"{self.where}: field {key!r} must be a list of {want} numbers, got {value!r}"
            )
        if not all(math.isfinite(v) for v in value):
            raise ValueError(f"{self.where}: field {key!r} must be finite, got {value!r}")
        return tuple(float(v) for v in value)

    def text(self, key: str, default: Any = ...) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise ValueError(f"{self.where}: field {key!r} must be a string, got {value!r}")
        return value

    def vertices(self, key: str) -> tuple[tuple[float, float, float], ...]:
        value = self._get(key)
        if not isinstance(value, list):
            raise ValueError(f"{self.where}: field {key!r} must be a list of [x, y, z]")
        return tuple(
            _Fields(f"{self.where}.{key}[{i}]", {"v": v}).vector("v", (3,))  # type: ignore[misc]
            for i, v in enumerate(value)
        )

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise ValueError(f"{self.where}: unknown field(s) {', '.join(map(repr, unknown))}")


def _cylinder(f: _Fields) -> Obstacle:
    axis = f.text("axis", "z")
    if axis not in ("x", "y", "z"):
        raise ValueError(f"{f.where}: field 'axis' must be 'x', 'y' or 'z', got {axis!r}")
    x, y = f.vector("centre", (2,))
    return Cylinder(
        (x, y),
        f.number("diameter"),
        f.number("height", allow_unknown=True),
        axis="x" if axis == "x" else "y" if axis == "y" else "z",
        name=f.text("name", ""),
    )


def _box(f: _Fields) -> Obstacle:
    size = f.vector("size", (3,))
    x, y = f.vector("centre", (2,))
    return Box((x, y), (size[0], size[1], size[2]), f.number("yaw", 0.0), name=f.text("name", ""))


def _sphere(f: _Fields) -> Obstacle:
    c = f.vector("centre", (3,))
    return Sphere((c[0], c[1], c[2]), f.number("radius"), name=f.text("name", ""))


def _polyhedron(f: _Fields) -> Obstacle:
    return Polyhedron(f.vertices("vertices"), name=f.text("name", ""))


def _slice(f: _Fields) -> Obstacle:
    t1, d = f.vector("t1", (2,)), f.vector("d", (2,))
    return Slice(
        t1[0], t1[1], d[0], d[1], f.number("height", allow_unknown=True), name=f.text("name", "")
    )


_SHAPES: dict[str, Callable[[_Fields], Obstacle]] = {
    "cylinder": _cylinder,
    "box": _box,
    "sphere": _sphere,
    "polyhedron": _polyhedron,
    "slice": _slice,
}


def _configuration(f: _Fields, key: str, value: Any = ...) -> Q:
    if value is ...:
        q = f.vector(key, (3,))
    else:
        q = _Fields(f"{f.where}.{key}", {"q": value}).vector("q", (3,))
    if not bool(in_limits(q)[0]):
        raise ValueError(f"{f.where}: field {key!r} {list(q)} is outside the joint limits")
    return (q[0], q[1], q[2])


def _task(table: Any) -> SceneTask:
    f = _Fields("[task]", table)
    start = _configuration(f, "start")
    goal = _configuration(f, "goal")
    via_list = f._get("via", [])
    if not isinstance(via_list, list):
        raise ValueError("[task]: field 'via' must be a list of [θ1, θ2, θ3]")
    via = tuple(_configuration(f, f"via[{i}]", v) for i, v in enumerate(via_list))
    f.finish()
    return SceneTask(start, goal, via)


def parse_scene(data: Mapping[str, Any]) -> Scene:
    """Build a scene from parsed TOML.

    Raises:
        ValueError: naming the table and field at fault.
    """
    unknown = sorted(set(data) - {"obstacle", "task"})
    if unknown:
        raise ValueError(f"scene: unknown table(s) {', '.join(map(repr, unknown))}")
    tables = data.get("obstacle", [])
    if not isinstance(tables, list):
        raise ValueError("scene: 'obstacle' must be an array of tables ([[obstacle]])")
    obstacles: list[Obstacle] = []
    for i, table in enumerate(tables):
        f = _Fields(f"obstacle[{i}]", table)
        shape = f.text("shape")
        if shape not in _SHAPES:
            raise ValueError(
                f"{f.where}: field 'shape' must be one of {sorted(_SHAPES)}, got {shape!r}"
            )
        f.where = f"obstacle[{i}] ({shape})"
        try:
            obstacle = _SHAPES[shape](f)
        except ValueError as err:
            if str(err).startswith(f.where):
                raise
            raise ValueError(f"{f.where}: {err}") from err
        f.finish()
        obstacles.append(obstacle)
    task = _task(data["task"]) if "task" in data else None
    return Scene(tuple(obstacles), task)


def load_scene(path: str | Path) -> Scene:
    """Read a scene file.

    Raises:
        ValueError: the file is not valid TOML or not a valid scene (names the file).
        OSError: the file cannot be read.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        scene = parse_scene(data)
    except (tomllib.TOMLDecodeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from err
    log.debug("loaded scene %s: %d obstacle(s)", path, len(scene.obstacles))
    return scene
