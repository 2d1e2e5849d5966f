"""Scenarios: what happens on the bench, and when (a TOML timeline; format in sim/README.md).

A scenario names the obstacles on the bench at the start (obstacle tables in the scene
file format of `cell.scene`, parsed by `cell.scene.parse_scene`: one parser for both),
then `[[event]]` tables that add, move or remove named obstacles at `t_s`, the camera
and plant settings, the noise `seed`, and `[[task]]` tables that `workcell up` sends to
the planner as TASK messages.  Times are simulated seconds from the start.

Every query is a pure function of the parsed file, so a scenario replays identically.
`settings_toml` writes a scenario's settings back as a scenario file (`workcell sim
--print-config`; examples/config/sim.toml is the defaults).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cell.camera import CameraCalibration
from cell.obstacles import HalfSpace, Obstacle, Polyhedron, Slice
from cell.robot import LOWER_DEG, UPPER_DEG
from cell.scene import load_scene, parse_scene
from protocol.messages import Q, Task
from protocol.tomlconfig import as_table, dump_toml, print_config_header
from sim.camera import CameraNoise
from sim.params import PlantParams

log = logging.getLogger(__name__)

OBSTACLE_KEY = "obstacle"
"""The scene files' array of obstacle tables, `[[obstacle]]`."""

PLACE_CLEARANCE_MM = 30.0
"""An added obstacle is put down only this far from the physical arm (see `sim.daemon`)."""

Action = Literal["add", "move", "remove"]
ACTIONS: tuple[Action, ...] = ("add", "move", "remove")

_TOP_KEYS = {
    "name",
    "description",
    "seed",
    "duration_s",
    "scene",
    OBSTACLE_KEY,
    "event",
    "task",
    "camera",
    "plant",
    "place_clearance_mm",
}
_EVENT_KEYS = {"t_s", "add", "move", "remove", "to_mm", "by_mm", "duration_s"}
_TASK_KEYS = {"goal_deg", "start_deg", "via_deg", "vital", "repeat", "at_s", "approach_mm"}
_CAMERA_KEYS = {"width_px", "height_px", "fps", "noise"}


@dataclass(frozen=True, slots=True)
class ObstacleEvent:
    """One change on the bench.

    Args:
        t_s: when it starts.
        action: "add", "move" or "remove".
        name: the obstacle's name.
        obstacle: the obstacle once the event is complete (for "remove": as it was).
        by_mm: for "move", the (dx, dy) translation in the bench plane.
        duration_s: for "move", how long the motion takes (0 = a jump, as when a person
            picks an object up and puts it down elsewhere between two camera frames).
    """

    t_s: float
    action: Action
    name: str
    obstacle: Obstacle
    by_mm: tuple[float, float] = (0.0, 0.0)
    duration_s: float = 0.0

    @property
    def end_s(self) -> float:
        """When the change is complete."""
        return self.t_s + self.duration_s


@dataclass(frozen=True, slots=True)
class ScenarioTask:
    """A task for the planner, sent at `at_s` (§6.6: pick at +30°, place at +150°)."""

    goal_deg: Q
    via_deg: tuple[Q, ...] = ()
    start_deg: Q | None = None
    vital: tuple[bool, ...] = ()
    repeat: int = 1
    at_s: float = 0.0
    approach_mm: float = 0.0

    def message(self, task_id: int) -> Task:
        """The TASK message for this task."""
        return Task(
            task_id=task_id,
            goal_deg=self.goal_deg,
            start_deg=self.start_deg,
            via_deg=self.via_deg,
            vital=self.vital,
            repeat=self.repeat,
            approach_mm=self.approach_mm,
        )


@dataclass(frozen=True, slots=True)
class CameraSettings:
    """Resolution, frame rate and noise of the overhead camera for one scenario."""

    calibration: CameraCalibration = field(default_factory=CameraCalibration)
    fps: float = 25.0
    noise: CameraNoise = field(default_factory=CameraNoise)


@dataclass(frozen=True, slots=True)
class Scenario:
    """A parsed scenario: initial obstacles, the event timeline, settings and tasks."""

    name: str
    initial: tuple[Obstacle, ...]
    events: tuple[ObstacleEvent, ...]
    tasks: tuple[ScenarioTask, ...] = ()
    camera: CameraSettings = field(default_factory=CameraSettings)
    plant: PlantParams = field(default_factory=PlantParams)
    seed: int = 0
    duration_s: float | None = None
    description: str = ""
    place_clearance_mm: float = PLACE_CLEARANCE_MM

    def obstacles_at(self, t_s: float) -> tuple[Obstacle, ...]:
        """What stands on the bench at simulated time `t_s` (events at exactly t_s included)."""
        return tuple(self.bench_at(t_s).values())

    def bench_at(self, t_s: float) -> dict[str, Obstacle]:
        """`obstacles_at` by name (an unnamed initial obstacle is "obstacle-<index>")."""
        bench: dict[str, Obstacle] = {obstacle_name(o, i): o for i, o in enumerate(self.initial)}
        for ev in self.events:
            if ev.t_s > t_s:
                break
            if ev.action == "add":
                bench[ev.name] = ev.obstacle
            elif ev.action == "remove":
                del bench[ev.name]
            elif t_s >= ev.end_s:
                bench[ev.name] = ev.obstacle
            else:
                fraction = (t_s - ev.t_s) / ev.duration_s
                back = (ev.by_mm[0] * (fraction - 1.0), ev.by_mm[1] * (fraction - 1.0))
                bench[ev.name] = translate_xy(ev.obstacle, back)
        return bench

    def events_between(self, t0_s: float, t1_s: float) -> tuple[ObstacleEvent, ...]:
        """Events that start in the half-open interval (t0_s, t1_s]."""
        return tuple(ev for ev in self.events if t0_s < ev.t_s <= t1_s)

    def moving_at(self, t_s: float) -> bool:
        """Whether an obstacle is in continuous motion at `t_s` (frames must be re-rendered)."""
        return any(ev.action == "move" and ev.t_s <= t_s < ev.end_s for ev in self.events)

    @property
    def task_messages(self) -> tuple[tuple[float, Task], ...]:
        """(at_s, TASK) for every task, ids from 1 in file order."""
        return tuple((t.at_s, t.message(i)) for i, t in enumerate(self.tasks, start=1))


def obstacle_name(obstacle: Obstacle, index: int) -> str:
    """The name the timeline (and `sim.truth`) knows an obstacle by: its own, or obstacle-<i>."""
    return obstacle.name or f"obstacle-{index}"


def translate_xy(obstacle: Obstacle, by_mm: tuple[float, float]) -> Obstacle:
    """The obstacle moved by (dx, dy) in the bench plane.  A Slice is polar: it cannot move."""
    dx, dy = by_mm
    if isinstance(obstacle, Slice | HalfSpace):
        kind = type(obstacle).__name__.lower()
        raise ValueError(f"{kind} {obstacle.name!r} cannot be moved (remove it and add another)")
    if isinstance(obstacle, Polyhedron):
        v = np.asarray(obstacle.vertices_mm) + [dx, dy, 0.0]
        return dataclasses.replace(obstacle, vertices_mm=tuple(map(tuple, v.tolist())))
    c = obstacle.centre_mm
    moved = (c[0] + dx, c[1] + dy, *c[2:])
    return dataclasses.replace(obstacle, centre_mm=moved)  # type: ignore[arg-type]


def centre_xy(obstacle: Obstacle) -> tuple[float, float]:
    """The centre of the obstacle's bounding box in the bench plane, mm."""
    lo, hi = obstacle.bounds()
    return (float(lo[0] + hi[0]) / 2.0, float(lo[1] + hi[1]) / 2.0)


def obstacle_detail(obstacle: Obstacle) -> dict[str, object]:
    """The obstacle's type and parameters as plain msgpack-able values (for SimEvent.detail)."""
    detail: dict[str, object] = {"type": type(obstacle).__name__.lower()}
    for f in dataclasses.fields(obstacle):
        value = getattr(obstacle, f.name)
        detail[f.name] = np.asarray(value).tolist() if isinstance(value, tuple) else value
    return detail


# --- parsing ---------------------------------------------------------------------------


def _fail(where: str, message: str) -> ValueError:
    return ValueError(f"{where}: {message}")


def _check_keys(where: str, table: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise _fail(where, f"unknown field(s) {unknown}; allowed: {sorted(allowed)}")


def _number(
    where: str, value: Any, *, minimum: float | None = None, positive: bool = False
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _fail(where, f"must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise _fail(where, f"must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise _fail(where, f"must be >= {minimum}, got {value!r}")
    return float(value)


def _xy(where: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise _fail(where, f"must be [x, y] in mm, got {value!r}")
    return (_number(where, value[0]), _number(where, value[1]))


def _joint_config(where: str, value: Any) -> Q:
    if not isinstance(value, list) or len(value) != 3:
        raise _fail(where, f"must be [θ1, θ2, θ3] in degrees, got {value!r}")
    q = tuple(_number(where, v) for v in value)
    for v, lo, hi, joint in zip(q, LOWER_DEG, UPPER_DEG, ("θ1", "θ2", "θ3"), strict=True):
        if not lo <= v <= hi:
            raise _fail(where, f"{joint} = {v}° is outside the joint limits [{lo}, {hi}]")
    return (q[0], q[1], q[2])


def _obstacles(where: str, tables: Any) -> tuple[Obstacle, ...]:
    """Obstacle tables through the scene parser (the one parser of the format)."""
    if not isinstance(tables, list):
        raise _fail(where, f"must be an array of tables, got {type(tables).__name__}")
    try:
        return parse_scene({OBSTACLE_KEY: tables}).obstacles
    except ValueError as err:
        raise _fail(where, str(err)) from err


def _parse_event(
    where: str,
    table: Any,
    bench: dict[str, Obstacle],
    last_t_s: float,
    busy_until: dict[str, float],
) -> ObstacleEvent:
    if not isinstance(table, dict):
        raise _fail(where, "must be a table")
    _check_keys(where, table, _EVENT_KEYS)
    if "t_s" not in table:
        raise _fail(where, "needs t_s (seconds from the start)")
    t_s = _number(f"{where}.t_s", table["t_s"], minimum=0.0)
    if t_s < last_t_s:
        raise _fail(
            where, f"t_s = {t_s} comes before the previous event's {last_t_s}: sort the events"
        )
    actions = [a for a in ACTIONS if a in table]
    if len(actions) != 1:
        raise _fail(where, f"needs exactly one of {list(ACTIONS)}, got {actions}")
    action = actions[0]
    extra = {"to_mm", "by_mm", "duration_s"} & set(table)
    if action != "move" and extra:
        raise _fail(where, f"{sorted(extra)} only apply to a move")
    if action == "add":
        (obstacle,) = _obstacles(f"{where}.add", [table["add"]])
        if not obstacle.name:
            raise _fail(
                f"{where}.add", "an added obstacle needs a name (to move or remove it later)"
            )
        if obstacle.name in bench:
            raise _fail(
                f"{where}.add", f"an obstacle named {obstacle.name!r} is already on the bench"
            )
        bench[obstacle.name] = obstacle
        return ObstacleEvent(t_s, "add", obstacle.name, obstacle)
    name = table[action]
    if not isinstance(name, str) or name not in bench:
        raise _fail(
            f"{where}.{action}",
            f"no obstacle named {name!r} on the bench at t = {t_s} s (there are {sorted(bench)})",
        )
    if busy_until.get(name, -math.inf) > t_s:
        raise _fail(where, f"{name!r} is still moving until t = {busy_until[name]} s")
    if action == "remove":
        return ObstacleEvent(t_s, "remove", name, bench.pop(name))
    if ("to_mm" in table) == ("by_mm" in table):
        raise _fail(where, "a move needs exactly one of to_mm = [x, y] or by_mm = [dx, dy]")
    current = bench[name]
    if "to_mm" in table:
        tx, ty = _xy(f"{where}.to_mm", table["to_mm"])
        cx, cy = centre_xy(current)
        by_mm = (tx - cx, ty - cy)
    else:
        by_mm = _xy(f"{where}.by_mm", table["by_mm"])
    duration_s = _number(f"{where}.duration_s", table.get("duration_s", 0.0), minimum=0.0)
    try:
        moved = translate_xy(current, by_mm)
    except ValueError as err:
        raise _fail(where, str(err)) from err
    bench[name] = moved
    busy_until[name] = t_s + duration_s
    return ObstacleEvent(t_s, "move", name, moved, by_mm, duration_s)


def _parse_task(where: str, table: Any) -> ScenarioTask:
    if not isinstance(table, dict):
        raise _fail(where, "must be a table")
    _check_keys(where, table, _TASK_KEYS)
    if "goal_deg" not in table:
        raise _fail(where, "needs goal_deg = [θ1, θ2, θ3]")
    via_raw = table.get("via_deg", [])
    if not isinstance(via_raw, list):
        raise _fail(f"{where}.via_deg", "must be a list of [θ1, θ2, θ3]")
    via = tuple(_joint_config(f"{where}.via_deg[{i}]", v) for i, v in enumerate(via_raw))
    moves = len(via) + 1
    vital_raw = table.get("vital", True)
    if isinstance(vital_raw, bool):
        vital = (vital_raw,) * moves
    elif (
        isinstance(vital_raw, list)
        and len(vital_raw) == moves
        and all(isinstance(v, bool) for v in vital_raw)
    ):
        vital = tuple(vital_raw)
    else:
        raise _fail(
            f"{where}.vital",
            f"must be true/false or {moves} booleans (one per move), got {vital_raw!r}",
        )
    repeat = table.get("repeat", 1)
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise _fail(f"{where}.repeat", f"must be an integer >= 1, got {repeat!r}")
    return ScenarioTask(
        goal_deg=_joint_config(f"{where}.goal_deg", table["goal_deg"]),
        via_deg=via,
        start_deg=(
            _joint_config(f"{where}.start_deg", table["start_deg"])
            if "start_deg" in table
            else None
        ),
        vital=vital,
        repeat=repeat,
        at_s=_number(f"{where}.at_s", table.get("at_s", 0.0), minimum=0.0),
        approach_mm=_number(f"{where}.approach_mm", table.get("approach_mm", 0.0), minimum=0.0),
    )


def _parse_camera(table: Any) -> CameraSettings:
    if not isinstance(table, dict):
        raise _fail("[camera]", "must be a table")
    _check_keys("[camera]", table, _CAMERA_KEYS)
    base = CameraCalibration()
    width = table.get("width_px", base.width_px)
    height = table.get("height_px", base.height_px)
    try:
        calibration = base.for_resolution(width, height)
    except (ValueError, TypeError, ZeroDivisionError) as err:
        raise _fail("[camera]", f"bad resolution {width!r} x {height!r}: {err}") from err
    fps = _number("[camera].fps", table.get("fps", 25.0), positive=True)
    noise_table = table.get("noise", {})
    if not isinstance(noise_table, dict):
        raise _fail("[camera.noise]", "must be a table")
    names = {f.name for f in dataclasses.fields(CameraNoise)}
    _check_keys("[camera.noise]", noise_table, names)
    try:
        noise = CameraNoise(**noise_table)
    except (ValueError, TypeError) as err:
        raise _fail("[camera.noise]", str(err)) from err
    return CameraSettings(calibration, fps, noise)


def _parse_plant(table: Any) -> PlantParams:
    """Plant overrides through sim.params' own reader (nested tables, names the key at fault)."""
    try:
        return PlantParams.from_mapping(table)
    except ValueError as err:
        raise _fail("[plant]", str(err)) from err


def parse_scenario(data: Mapping[str, Any], base_dir: Path | None = None) -> Scenario:
    """Build a Scenario from parsed TOML; ValueError names the table and field at fault.

    Args:
        data: the TOML document.
        base_dir: where a relative `scene = "file.toml"` is looked up (the scenario's folder).
    """
    _check_keys("scenario", data, _TOP_KEYS)
    initial: list[Obstacle] = []
    if "scene" in data:
        if not isinstance(data["scene"], str):
            raise _fail("scene", f"must be a path to a scene file, got {data['scene']!r}")
        path = Path(data["scene"])
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        try:
            initial += load_scene(path).obstacles
        except (OSError, ValueError) as err:
            raise _fail("scene", f"cannot load {path}: {err}") from err
    initial += _obstacles(f"[[{OBSTACLE_KEY}]]", data.get(OBSTACLE_KEY, []))
    bench: dict[str, Obstacle] = {}
    for i, o in enumerate(initial):
        name = obstacle_name(o, i)
        if name in bench:
            raise _fail(f"[[{OBSTACLE_KEY}]]", f"two obstacles are named {name!r}")
        bench[name] = o
    events: list[ObstacleEvent] = []
    busy_until: dict[str, float] = {}
    raw_events = data.get("event", [])
    if not isinstance(raw_events, list):
        raise _fail("[[event]]", "must be an array of tables")
    for i, table in enumerate(raw_events):
        last = events[-1].t_s if events else 0.0
        events.append(_parse_event(f"[[event]] #{i + 1}", table, bench, last, busy_until))
    raw_tasks = data.get("task", [])
    if not isinstance(raw_tasks, list):
        raise _fail("[[task]]", "must be an array of tables")
    tasks = tuple(_parse_task(f"[[task]] #{i + 1}", t) for i, t in enumerate(raw_tasks))
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _fail("seed", f"must be an integer >= 0, got {seed!r}")
    duration = data.get("duration_s")
    name = data.get("name", "")
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise _fail("name/description", "must be strings")
    return Scenario(
        name=name,
        initial=tuple(initial),
        events=tuple(events),
        tasks=tasks,
        camera=_parse_camera(data.get("camera", {})),
        plant=_parse_plant(data.get("plant", {})),
        seed=seed,
        duration_s=None if duration is None else _number("duration_s", duration, positive=True),
        description=description,
        place_clearance_mm=_number(
            "place_clearance_mm",
            data.get("place_clearance_mm", PLACE_CLEARANCE_MM),
            minimum=0.0,
        ),
    )


SETTINGS_HEADER = (
    "The scenario's settings, not its bench: scene, [[obstacle]], [[event]] and [[task]]",
    "are not printed, so this is a scenario with an empty bench and no tasks.  The sim's",
    "command-line options (--rate-hz, --speed, --watchdog-ms …) are not part of a scenario.",
)


def settings_toml(scenario: Scenario) -> str:
    """The scenario's settings (all but its bench and tasks) as a scenario file.

    `parse_scenario` reads it back to `scenario` with no obstacles, events or tasks.  The
    camera is written as its resolution (the calibration `[camera]` makes of it), as
    `_parse_camera` reads it; a scenario built in code with another calibration is
    written as the one of its resolution.
    """
    camera = scenario.camera
    document = {
        **as_table(scenario, exclude={"initial", "events", "tasks", "camera", "plant"}),
        "camera": {
            "width_px": camera.calibration.width_px,
            "height_px": camera.calibration.height_px,
            "fps": camera.fps,
            "noise": as_table(camera.noise),
        },
        "plant": as_table(scenario.plant),
    }
    header = [*print_config_header("sim", "--scenario FILE"), *SETTINGS_HEADER]
    return dump_toml(document, header)


def load_scenario(path: str | Path) -> Scenario:
    """Read and parse a scenario file; ValueError (with the file name) on bad content."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{p}: not valid TOML: {err}") from err
    try:
        scenario = parse_scenario(data, base_dir=p.parent)
    except ValueError as err:
        raise ValueError(f"{p}: {err}") from err
    log.debug(
        "loaded scenario %s: %d obstacles, %d events, %d tasks",
        p,
        len(scenario.initial),
        len(scenario.events),
        len(scenario.tasks),
    )
    return scenario
