"""`workcell soak`'s generator: one random but reproducible run of the cell from a seed.

A run is a scenario TOML (obstacles put down, moved and taken away; tasks) plus a list of
faults to inject, all drawn from `numpy.random.default_rng(seed)`, so `--seed S --runs 1`
re-runs exactly the run that had seed S in a campaign (run i of a campaign has seed S + i).

What is valid, and why:

- obstacles are the kinds vision has templates for (`services/vision/templates.toml`, read
  here so the two cannot drift apart), their whole footprint inside the camera's field with
  a margin (`FIELD_MARGIN_MM`), apart from each other by `SEPARATION_MM` wherever each of
  them ever stands (so vision sees separate silhouettes);
- no obstacle, anywhere it ever stands, comes closer than `CLEAR_MM` to the configurations
  the cell must always be able to reach: the arm's start (park), the controller's idle
  swing (§6.5, waist ±30°, sampled every degree) and every task's start, via and goal —
  measured with `cell.collision.clearance_mm` on the planner's model (margin included).
  Otherwise a task would be unreachable, or the arm would start inside an obstacle, and
  the run would measure the generator rather than the cell;
- task configurations are within the joint limits and `CLEAR_MM` above the bench; so are
  the recovery goals (one per fault: the task the campaign sends when the fault is over).

Moves are glides (1–3 s) or jumps (0 s, "picked up and put down elsewhere"), some while the
arm moves: the sim never holds a move back (sim/README.md), so a move can push an obstacle
into the arm; the report marks such contacts (`obstacle_moving`) rather than avoiding them.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.camera import CameraCalibration
from cell.collision import bench_clearance_mm, clearance_mm
from cell.obstacles import Obstacle
from cell.robot import LOWER_DEG, PARK_DEG, UPPER_DEG
from cell.scene import parse_scene
from sim.scenario import translate_xy

FAULT_KINDS: tuple[str, ...] = (
    "kill-planner",
    "kill-vision",
    "kill-sim",
    "kill-controller",
    "kill-router",
    "g64-drop",
    "g64-delay",
    "cpu-load",
    "serial-noise",
)
"""Every fault the campaign knows; the default `--faults`."""

KILL_TARGETS: Mapping[str, str] = {
    "kill-planner": "planner",
    "kill-vision": "vision",
    "kill-sim": "sim",
    "kill-controller": "controller",
    "kill-router": "router",
}

TEMPLATES = Path(__file__).resolve().parents[1] / "vision" / "templates.toml"
"""What vision knows: the obstacle kinds the generator puts down."""

CLEAR_MM = 20.0
"""Gap kept between every obstacle and every configuration the cell must reach."""
FIELD_MARGIN_MM = 10.0
"""Every footprint lies this far inside the camera's field."""
SEPARATION_MM = 40.0
"""Gap between the footprints' enclosing circles of two obstacles."""
IDLE_WAIST_DEG = (-32.0, 32.0)
"""The controller's idle swing (±30°, services/controller/config.py) and a little beyond."""
FIRST_FAULT_S = 6.0
"""No fault before this (scenario seconds): the cell is up and has its first task."""
FAULT_GAP_S = 5.0
"""Faults at least this far apart, so each one's safe state and recovery are its own."""
TAIL_S = 5.0
"""No fault in the last seconds of a run: its recovery must be observable."""
_ATTEMPTS = 400


@dataclass(frozen=True, slots=True)
class Template:
    """One kind of obstacle vision can recognise, as a scene table maker."""

    name: str
    shape: str
    dims_mm: tuple[float, float, float]
    """cylinder: diameter, height; lying-cylinder: diameter, length; box: l, w, h."""

    def table(self, name: str, xy: tuple[float, float], rng: np.random.Generator) -> dict[str, Any]:
        """The scene-file table for this kind at `xy`, with a random yaw or axis."""
        centre = [round(xy[0], 1), round(xy[1], 1)]
        if self.shape == "cylinder":
            d, h, _ = self.dims_mm
            return {"shape": "cylinder", "name": name, "centre": centre, "diameter": d, "height": h}
        if self.shape == "lying-cylinder":
            d, length, _ = self.dims_mm
            axis = "x" if rng.random() < 0.5 else "y"
            return {
                "shape": "cylinder",
                "name": name,
                "centre": centre,
                "diameter": d,
                "height": length,
                "axis": axis,
            }
        length, width, height = self.dims_mm
        yaw = round(float(rng.uniform(0.0, 180.0)), 1)
        return {
            "shape": "box",
            "name": name,
            "centre": centre,
            "size": [length, width, height],
            "yaw": yaw,
        }


def load_templates(path: Path = TEMPLATES) -> tuple[Template, ...]:
    """The dimensioned templates of vision's template file (learned ones without size skipped)."""
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    out = []
    for t in data.get("template", []):
        shape = t.get("shape")
        if shape == "cylinder" and "height_mm" in t:
            dims = (float(t["diameter_mm"]), float(t["height_mm"]), 0.0)
        elif shape == "lying-cylinder":
            dims = (float(t["diameter_mm"]), float(t["length_mm"]), 0.0)
        elif shape == "box" and "height_mm" in t:
            dims = (float(t["length_mm"]), float(t["width_mm"]), float(t["height_mm"]))
        else:
            continue
        if all(math.isfinite(v) for v in dims):
            out.append(Template(str(t["name"]), shape, dims))
    if not out:
        raise ValueError(f"{path}: no dimensioned templates")
    return tuple(out)


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault to inject at `t_s` scenario seconds.

    Args:
        kind: one of `FAULT_KINDS`.
        t_s: when, in seconds after the sim started.
        down_s: kill-*: how long the daemon stays dead before the campaign restarts it.
        pause_ms: g64-drop: how long the sim is stopped; g64-delay: each pause.
        window_s: g64-delay, cpu-load, serial-noise: how long the fault lasts.
        bit_error_rate: serial-noise: the probability of each bit on the cables flipping.
    """

    kind: str
    t_s: float
    down_s: float = 0.0
    pause_ms: float = 0.0
    window_s: float = 0.0
    bit_error_rate: float = 0.0

    def as_dict(self) -> dict[str, float | str]:
        """The fault's parameters that apply to its kind (for the report)."""
        out: dict[str, float | str] = {"kind": self.kind, "t_s": self.t_s}
        for name in ("down_s", "pause_ms", "window_s", "bit_error_rate"):
            value = getattr(self, name)
            if value:
                out[name] = value
        return out


@dataclass(frozen=True, slots=True)
class Placement:
    """One obstacle's life on the bench: where it stands from when to when."""

    table: dict[str, Any]
    add_s: float
    move_s: float | None = None
    by_mm: tuple[float, float] = (0.0, 0.0)
    glide_s: float = 0.0
    remove_s: float | None = None

    @property
    def name(self) -> str:
        """The obstacle's name in the scenario."""
        return str(self.table["name"])


@dataclass(frozen=True, slots=True)
class TaskSpec:
    """One task: sent at `at_s`, via points then goal."""

    at_s: float
    goal_deg: tuple[float, float, float]
    via_deg: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True, slots=True)
class RunPlan:
    """Everything one run does, drawn from `seed`."""

    seed: int
    duration_s: float
    placements: tuple[Placement, ...]
    tasks: tuple[TaskSpec, ...]
    faults: tuple[Fault, ...]
    recovery_goals: tuple[tuple[float, float, float], ...] = ()
    """One goal per fault: the task the campaign sends once the fault is over, to see the
    cell take work again (without it a cell that stopped would stay stopped to the end)."""
    obstacles: tuple[Obstacle, ...] = field(default=(), repr=False, compare=False)
    """Every position any obstacle ever takes (what the checks were made against)."""

    @property
    def serial_links(self) -> bool:
        """serial-noise needs the fig 3.12 cables on ptys."""
        return any(f.kind == "serial-noise" for f in self.faults)

    def scenario_toml(self) -> str:
        """The run as a scenario file that `sim.scenario.load_scenario` accepts."""
        lines = [
            f"name = {_toml(f'soak-{self.seed}')}",
            f"description = {_toml('workcell soak run (generated from the seed)')}",
            f"seed = {self.seed % 2**31}",
            f"duration_s = {_toml(self.duration_s)}",
            "",
            "# encoders read 0 at 0° from power-up: the controller runs --no-calibrate",
            "[plant.joints]",
            "random_zero = false",
        ]
        for p in self.placements:
            if p.add_s == 0.0:
                lines += ["", "[[obstacle]]", *(f"{k} = {_toml(v)}" for k, v in p.table.items())]
        for t_s, event in self._events():
            lines += ["", "[[event]]", f"t_s = {_toml(t_s)}"]
            lines += [f"{k} = {_toml(v)}" for k, v in event.items()]
        for task in self.tasks:
            lines += ["", "[[task]]", f"at_s = {_toml(task.at_s)}"]
            if task.via_deg:
                lines.append(f"via_deg = {_toml([list(v) for v in task.via_deg])}")
            lines.append(f"goal_deg = {_toml(list(task.goal_deg))}")
        return "\n".join(lines) + "\n"

    def _events(self) -> list[tuple[float, dict[str, Any]]]:
        events: list[tuple[float, int, dict[str, Any]]] = []
        for i, p in enumerate(self.placements):
            if p.add_s > 0.0:
                events.append((p.add_s, i, {"add": p.table}))
            if p.move_s is not None:
                move: dict[str, Any] = {"move": p.name, "by_mm": list(p.by_mm)}
                if p.glide_s:
                    move["duration_s"] = p.glide_s
                events.append((p.move_s, i, move))
            if p.remove_s is not None:
                events.append((p.remove_s, i, {"remove": p.name}))
        return [(t, e) for t, _, e in sorted(events, key=lambda item: (item[0], item[1]))]


def _toml(value: Any) -> str:
    """A TOML literal for the few value types a scenario needs."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string for plain text
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"no TOML for {value!r}")


def protected_configurations() -> np.ndarray:
    """The arm's start (park) and the idle swing, every degree. Shape (n, 3)."""
    waist = np.arange(IDLE_WAIST_DEG[0], IDLE_WAIST_DEG[1] + 0.5, 1.0)
    swing = np.column_stack(
        [waist, np.full_like(waist, PARK_DEG[1]), np.full_like(waist, PARK_DEG[2])]
    )
    return np.vstack([np.asarray(PARK_DEG, np.float64), swing])


def _footprint_ok(obstacle: Obstacle, bounds: tuple[float, float, float, float]) -> bool:
    x0, x1, y0, y1 = bounds
    fp = obstacle.footprint_xy()
    m = FIELD_MARGIN_MM
    return bool(
        (fp[:, 0] >= x0 + m).all()
        and (fp[:, 0] <= x1 - m).all()
        and (fp[:, 1] >= y0 + m).all()
        and (fp[:, 1] <= y1 - m).all()
    )


def _circle(obstacle: Obstacle) -> tuple[np.ndarray, float]:
    """Centre and radius of a circle around the footprint (centroid-based, not minimal)."""
    fp = obstacle.footprint_xy()
    c = fp.mean(axis=0)
    return c, float(np.linalg.norm(fp - c, axis=1).max())


def _apart(a: Obstacle, others: Sequence[Obstacle]) -> bool:
    ca, ra = _circle(a)
    for b in others:
        cb, rb = _circle(b)
        if float(np.linalg.norm(ca - cb)) < ra + rb + SEPARATION_MM:
            return False
    return True


def _positions(obstacle: Obstacle, p: Placement) -> list[Obstacle]:
    """Where the obstacle stands over its life: the start, the glide (sampled), the end."""
    if p.move_s is None:
        return [obstacle]
    steps = 8 if p.glide_s else 1
    return [
        translate_xy(obstacle, (p.by_mm[0] * k / steps, p.by_mm[1] * k / steps))
        for k in range(steps + 1)
    ]


def _obstacle(table: Mapping[str, Any]) -> Obstacle:
    """The scene parser's obstacle for one table (the sim reads it the same way)."""
    return parse_scene({"obstacle": [dict(table)]}).obstacles[0]


def _place(
    rng: np.random.Generator,
    index: int,
    template: Template,
    duration_s: float,
    placed: Sequence[Obstacle],
    protected: np.ndarray,
    bounds: tuple[float, float, float, float],
) -> tuple[Placement, list[Obstacle]] | None:
    """One obstacle's placement and timeline, or None when no valid one was drawn."""
    x0, x1, y0, y1 = bounds
    name = f"{template.name.split()[0]}-{index + 1}"
    for _ in range(_ATTEMPTS):
        xy = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
        table = template.table(name, xy, rng)
        add_s = 0.0 if rng.random() < 0.3 else round(float(rng.uniform(1.0, 0.5 * duration_s)), 2)
        move_s = remove_s = None
        by_mm = (0.0, 0.0)
        glide_s = 0.0
        end_s = add_s
        if rng.random() < 0.6:
            move_s = round(float(rng.uniform(add_s + 2.0, max(add_s + 2.5, 0.8 * duration_s))), 2)
            angle, dist = float(rng.uniform(0.0, 2 * math.pi)), float(rng.uniform(30.0, 120.0))
            by_mm = (
                round(float(dist * math.cos(angle)), 1),
                round(float(dist * math.sin(angle)), 1),
            )
            glide_s = 0.0 if rng.random() < 0.4 else round(float(rng.uniform(1.0, 3.0)), 2)
            end_s = move_s + glide_s
        if rng.random() < 0.5 and end_s + 2.0 < duration_s - 2.0:
            remove_s = round(float(rng.uniform(end_s + 2.0, duration_s - 2.0)), 2)
        placement = Placement(table, add_s, move_s, by_mm, glide_s, remove_s)
        positions = _positions(_obstacle(table), placement)
        if not all(_footprint_ok(o, bounds) and _apart(o, placed) for o in positions):
            continue
        if float(clearance_mm(protected, positions).min()) < CLEAR_MM:
            continue
        return placement, positions
    return None


def _configuration(
    rng: np.random.Generator, obstacles: Sequence[Obstacle], in_camera: bool
) -> tuple[float, float, float] | None:
    """A configuration within the limits, clear of the bench and of every obstacle position."""
    lo, hi = np.asarray(LOWER_DEG), np.asarray(UPPER_DEG)
    for _ in range(_ATTEMPTS):
        q = rng.uniform(lo, hi)
        if in_camera:
            q[0] = rng.uniform(35.0, 145.0)  # the camera's base angles: across the obstacles
        q = np.round(q, 1)
        if float(bench_clearance_mm(q)[0]) < CLEAR_MM:
            continue
        if obstacles and float(clearance_mm(q, obstacles)[0]) < CLEAR_MM:
            continue
        return (float(q[0]), float(q[1]), float(q[2]))
    return None


def _fault_times(rng: np.random.Generator, count: int, duration_s: float) -> list[float]:
    """`count` sorted times in [FIRST_FAULT_S, duration − TAIL_S], FAULT_GAP_S apart."""
    span = duration_s - TAIL_S - FIRST_FAULT_S - (count - 1) * FAULT_GAP_S
    if count and span < 0:
        need = FIRST_FAULT_S + TAIL_S + (count - 1) * FAULT_GAP_S
        raise ValueError(f"{count} fault(s) need a run of at least {need:g} s")
    base = np.sort(rng.uniform(0.0, span, count))
    return [round(float(FIRST_FAULT_S + b + i * FAULT_GAP_S), 2) for i, b in enumerate(base)]


def _fault(rng: np.random.Generator, kind: str, t_s: float) -> Fault:
    if kind in KILL_TARGETS:
        return Fault(kind, t_s, down_s=round(float(rng.uniform(0.5, 3.0)), 2))
    if kind == "g64-drop":
        return Fault(kind, t_s, pause_ms=round(float(rng.uniform(100.0, 300.0)), 1))
    if kind == "g64-delay":
        return Fault(
            kind,
            t_s,
            pause_ms=round(float(rng.uniform(15.0, 40.0)), 1),
            window_s=round(float(rng.uniform(1.0, 3.0)), 2),
        )
    if kind == "cpu-load":
        return Fault(kind, t_s, window_s=round(float(rng.uniform(2.0, 6.0)), 2))
    if kind == "serial-noise":
        ber = float(10 ** rng.uniform(-3.0, -2.0))
        return Fault(kind, t_s, window_s=round(float(rng.uniform(1.0, 4.0)), 2), bit_error_rate=ber)
    raise ValueError(f"unknown fault {kind!r}; expected one of {', '.join(FAULT_KINDS)}")


def generate_run(
    seed: int,
    faults: Sequence[str] = FAULT_KINDS,
    duration_s: float = 30.0,
    faults_per_run: int | None = None,
    templates: Sequence[Template] | None = None,
) -> RunPlan:
    """One run drawn from `seed`.

    Args:
        seed: the run's seed (`numpy.random.default_rng(seed)`).
        faults: the kinds to choose from.
        duration_s: cell time of the run, from the sim's start.
        faults_per_run: how many faults (distinct kinds, at most len(faults)); None = 1–3.
        templates: obstacle kinds (default: vision's template file).

    Raises:
        ValueError: an unknown fault kind, or a run too short for its faults.
    """
    unknown = sorted(set(faults) - set(FAULT_KINDS))
    if unknown:
        raise ValueError(f"unknown fault(s) {unknown}; expected some of {', '.join(FAULT_KINDS)}")
    if not duration_s >= FIRST_FAULT_S + TAIL_S:  # also refuses NaN
        raise ValueError(f"a run needs at least {FIRST_FAULT_S + TAIL_S:g} s, got {duration_s!r}")
    rng = np.random.default_rng(seed)
    kinds = templates or load_templates()
    bounds = CameraCalibration().bounds_mm
    protected = protected_configurations()
    placements: list[Placement] = []
    positions: list[Obstacle] = []
    for i in range(int(rng.integers(1, 4))):
        template = kinds[int(rng.integers(len(kinds)))]
        got = _place(rng, i, template, duration_s, positions, protected, bounds)
        if got is not None:
            placements.append(got[0])
            positions += got[1]
    tasks = []
    for at_s in np.sort(rng.uniform(1.0, max(1.5, duration_s - 8.0), int(rng.integers(2, 5)))):
        goal = _configuration(rng, positions, in_camera=rng.random() < 0.5)
        vias = [_configuration(rng, positions, in_camera=True)] if rng.random() < 0.4 else []
        if goal is None or None in vias:
            continue
        tasks.append(TaskSpec(round(float(at_s), 2), goal, tuple(v for v in vias if v)))
    wanted = int(rng.integers(1, 4)) if faults_per_run is None else faults_per_run
    count = min(len(faults), wanted)
    chosen = [faults[int(i)] for i in rng.permutation(len(faults))[:count]] if count else []
    times = _fault_times(rng, len(chosen), duration_s)
    injected = tuple(_fault(rng, kind, t) for kind, t in zip(chosen, times, strict=True))
    recovery = [_configuration(rng, positions, in_camera=rng.random() < 0.5) for _ in injected]
    return RunPlan(
        seed,
        duration_s,
        tuple(placements),
        tuple(tasks),
        injected,
        tuple(q or PARK_DEG for q in recovery),
        tuple(positions),
    )
