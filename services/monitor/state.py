"""What the monitor knows of the cell, rebuilt from the bus alone, and the JSON it pushes.

`MonitorState` is pure logic (no I/O): the app feeds it every decoded message with
`offer`, each camera frame with `offer_frame`, each liveliness change with `set_alive`,
and asks it for `snapshot()`, the JSON-ready view the page draws.  What it shows and
where it comes from:

- **arm**: the controller's STATE (`q_deg`, mode, path).  The arm's points (origin,
  elbow, fore-tip in mm) are computed here with `cell.robot.elbow_and_foretip`, so the
  page has no copy of the kinematics: it only projects the points (top view: x, y; side
  view: the distance from the base axis in the arm's plane, z).
- **path**: the planner's trajectory locus, reassembled from its transfer to the
  controller (`TransferReceiver` + `decode_locus`, as `workcell up` does); each move's
  configuration, its fore-tip and whether it is a vital via point.
- **obstacles**: the sim's SIM-EVENTs (obstacle-added / -moved / -removed carry the
  obstacle's parameters).  This is the sim's ground truth, not what vision detected:
  vision publishes no outlines on the bus, only the BLOCKED units they become; the page
  labels the outlines as ground truth and draws vision's view as the BLOCKED slice.
  A gliding move is drawn at its end from its start (the SIM-EVENT carries the obstacle
  as it will be).  Pixels are the cell's camera field (`cell.camera` defaults) at the
  frame's resolution, as the sim renders it.
- **slice**: the θ2–θ3 slice of vision's last BLOCKED transfer to the planner (vision's
  dynamic obstacles only, combined with nothing else) at the grid node nearest the arm's
  current θ1.
- **alive**, **events** (every decoded message but the high-rate streams, one line each
  by `services.cellup.console.describe`), **replans** (`services.cellup.report.Recorder`'s
  definitions and latencies).

Bad input from the network (a SIM-EVENT whose obstacle does not parse, a BLOCKED body
that does not fit the joint grid) is logged (rate-limited), counted in `rejected` and
dropped; nothing is half-applied.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.camera import CameraCalibration
from cell.grid import JointGrid
from cell.obstacles import Box, Cylinder, Obstacle, Polyhedron, Slice, Sphere
from cell.robot import LOWER_DEG, UPPER_DEG, elbow_and_foretip
from protocol.codes import Code
from protocol.errors import WorkcellError
from protocol.keys import Key
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    Frame,
    Message,
    MoveFlags,
    Q,
    SimEvent,
    State,
)
from protocol.transfer import TransferReceiver, decode_blocked, decode_locus
from services.cellup.console import MARKERS, SUMMARISED, describe
from services.cellup.report import Recorder

log = logging.getLogger(__name__)

OBSERVED: tuple[Code, ...] = tuple(
    c for c in Code if c not in (Code.FRAME, Code.G64_REQUEST, Code.G64_REPLY, Code.MOTOR_CURRENTS)
)
"""What the monitor decodes from `workcell/<cell>/**`.  Camera frames come on their own
latest-only subscription; G64 bus cycles and motor currents are not shown."""

WATCHED_PARTIES: tuple[str, ...] = ("sim", "vision", "planner", "controller")
"""Whose liveliness the page shows."""

EVENT_LOG_LINES = 60
"""How many of the latest event lines the page gets (older ones scroll away)."""

_NOT_LOGGED: frozenset[Code] = SUMMARISED | MARKERS | {Code.START_OF_FILE, Code.END_OF_FILE}
"""Counted, not listed in the event log (the console's summarised streams and markers;
transfers are listed once complete, as the locus or the BLOCKED world they carry)."""

_OBSTACLE_TYPES: dict[str, type[Sphere | Cylinder | Box | Polyhedron | Slice]] = {
    "sphere": Sphere,
    "cylinder": Cylinder,
    "box": Box,
    "polyhedron": Polyhedron,
    "slice": Slice,
}
"""The SIM-EVENT detail's "type" (the class name, lower case) → the model class."""

_WARN_EVERY_S = 10.0


def obstacle_from_detail(detail: Mapping[str, Any]) -> Obstacle:
    """Rebuild an obstacle model from a SIM-EVENT's `detail["obstacle"]`.

    The sim sends `{"type": <class name, lower case>, <field>: <value>, ...}` with tuples
    as lists; the model class checks the values itself.

    Raises:
        ValueError: unknown type, unknown or missing fields, values the model refuses.
    """
    kind = detail.get("type")
    cls = _OBSTACLE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ValueError(f"unknown obstacle type {kind!r}")

    def plain(value: Any) -> Any:
        return tuple(plain(v) for v in value) if isinstance(value, list) else value

    fields = {k: plain(v) for k, v in detail.items() if k != "type"}
    try:
        return cls(**fields)
    except TypeError as err:  # unknown or missing fields
        raise ValueError(f"{kind}: {err}") from None


def arm_points(q_deg: Q) -> list[list[float]]:
    """Origin, elbow and fore-tip of one configuration in mm, [[x, y, z], ...]."""
    elbow, foretip = elbow_and_foretip(q_deg)
    return [[0.0, 0.0, 0.0], _rounded(elbow[0]), _rounded(foretip[0])]


def _rounded(values: npt.ArrayLike, digits: int = 2) -> list[float]:
    return [round(float(v), digits) for v in np.asarray(values).ravel()]


@dataclass(frozen=True, slots=True)
class ShownObstacle:
    """One obstacle on the bench as the page draws it."""

    name: str
    kind: str
    outline_mm: list[list[float]]
    """Top-down silhouette polygon on the bench, (x, y) mm."""


@dataclass(frozen=True, slots=True)
class BlockedWorld:
    """Vision's last complete BLOCKED transfer."""

    step_deg: float
    units: npt.NDArray[np.bool_]
    grid: JointGrid
    rx_t: float


class MonitorState:
    """The monitor's picture of the cell.

    Args:
        calibration: the camera's pixel ↔ bench mapping (default: the cell's camera);
            resampled to each frame's resolution.
    """

    def __init__(self, calibration: CameraCalibration | None = None) -> None:
        self.calibration = calibration or CameraCalibration()
        self.recorder = Recorder()
        self.alive: dict[str, bool] = dict.fromkeys(WATCHED_PARTIES, False)
        self.state: State | None = None
        self.obstacles: dict[str, ShownObstacle] = {}
        self.locus_moves: list[dict[str, Any]] = []
        self.locus_path_id = 0
        self.locus_task_id = 0
        self.world: BlockedWorld | None = None
        self.frame: Frame | None = None
        self.frames_seen = 0
        self.events: deque[dict[str, Any]] = deque(maxlen=EVENT_LOG_LINES)
        self.events_seen = 0
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self._trajectories = TransferReceiver(CONTENT_TRAJECTORY)
        self._blocked = TransferReceiver(CONTENT_BLOCKED)
        self._last_state_shown: tuple[str, int] | None = None
        self._last_warning_t: dict[str, float] = {}

    # -- input --------------------------------------------------------------------------
    def offer(self, key: Key, msg: Message, rx_t: float) -> None:
        """Account for one message seen on the bus at wall-clock time `rx_t`."""
        self.counts[key.code.value] = self.counts.get(key.code.value, 0) + 1
        self.recorder.offer(key, msg, rx_t)
        if isinstance(msg, State) and key.sender == "controller":
            self.state = msg
        elif isinstance(msg, SimEvent):
            self._on_sim_event(msg)
        if key.code in (Code.START_OF_FILE, Code.TRAJECTORY, Code.BLOCKED, Code.END_OF_FILE):
            self._on_transfer(key, msg, rx_t)
        self._log_event(key, msg, rx_t)

    def offer_frame(self, frame: Frame) -> None:
        """Keep the latest camera frame (the app encodes it for the page at its own rate)."""
        if frame.encoding != "gray8" or len(frame.data) != frame.width * frame.height:
            self._reject("frame", f"frame {frame.seq}: {frame.encoding} {len(frame.data)} B")
            return
        self.frame = frame
        self.frames_seen += 1

    def set_alive(self, party: str, up: bool, rx_t: float) -> None:
        """A liveliness change of one party."""
        self.alive[party] = up
        self._add_event(rx_t, "cell", f"{party} is {'UP' if up else 'DOWN'}")

    def _on_transfer(self, key: Key, msg: Message, rx_t: float) -> None:
        if key.sender == "planner" and key.recipient == "controller":
            body = self._trajectories.offer(msg, key.sender)
            if body is not None:
                self._on_locus(body, rx_t)
        elif key.sender == "vision" and key.recipient == "planner":
            body = self._blocked.offer(msg, key.sender)
            if body is not None:
                self._on_blocked(body, rx_t)

    def _on_locus(self, body: bytes, rx_t: float) -> None:
        if not body:
            self._add_event(rx_t, "planner", "empty trajectory locus")
            return
        try:
            locus = decode_locus(body)
        except WorkcellError as err:  # a complete, intact transfer that is not a locus
            self._reject("locus", str(err))
            return
        self.locus_path_id, self.locus_task_id = locus.path_id, locus.task_id
        self.locus_moves = [
            {
                "q_deg": _rounded(m.q_deg),
                "foretip_mm": arm_points(m.q_deg)[2],
                "vital": bool(m.flags & MoveFlags.VITAL),
            }
            for m in locus.moves
        ]
        if locus.moves:
            self.recorder.locus(locus.path_id, [m.q_deg for m in locus.moves], rx_t)
        self._add_event(
            rx_t,
            "planner",
            f"trajectory locus path {locus.path_id} (task {locus.task_id}): "
            f"{len(locus.moves)} moves",
        )

    def _on_blocked(self, body: bytes, rx_t: float) -> None:
        if not body:
            self.world = None
            self._add_event(rx_t, "vision", "no obstacles: nothing BLOCKED")
            return
        try:
            step_deg, units = decode_blocked(body)
            grid = JointGrid(step_deg, LOWER_DEG, UPPER_DEG)
            if units.shape != grid.shape:
                raise ValueError(f"units {units.shape} do not fit the {step_deg:g}° grid")
        except (WorkcellError, ValueError) as err:
            self._reject("blocked", str(err))
            return
        self.world = BlockedWorld(step_deg, units, grid, rx_t)
        self._add_event(
            rx_t, "vision", f"{int(units.sum())} of {units.size} units BLOCKED at {step_deg:g}°"
        )

    def _on_sim_event(self, msg: SimEvent) -> None:
        if not msg.kind.startswith("obstacle-"):
            return
        name = msg.detail.get("name")
        if not isinstance(name, str):
            self._reject("sim-event", f"{msg.kind} without a name")
            return
        if msg.kind == "obstacle-removed":
            self.obstacles.pop(name, None)
            return
        detail = msg.detail.get("obstacle")
        try:
            if not isinstance(detail, Mapping):
                raise ValueError("no obstacle parameters")
            model = obstacle_from_detail(detail)
            outline = model.footprint_xy(48)
        except ValueError as err:
            self._reject("sim-event", f"{msg.kind} {name}: {err}")
            return
        self.obstacles[name] = ShownObstacle(
            name, str(detail["type"]), [_rounded(p, 1) for p in outline]
        )

    def _log_event(self, key: Key, msg: Message, rx_t: float) -> None:
        if key.code in _NOT_LOGGED:
            return
        if isinstance(msg, State):  # the mode or path changing, not every sample
            now = (msg.mode, msg.path_id)
            if now == self._last_state_shown:
                return
            self._last_state_shown = now
        self._add_event(rx_t, "bus", describe(key, msg))

    def _add_event(self, t: float, source: str, text: str) -> None:
        self.events_seen += 1
        self.events.append(
            {"n": self.events_seen, "t": round(t, 3), "source": source, "text": text}
        )

    def _reject(self, what: str, reason: str) -> None:
        self.rejected[what] = self.rejected.get(what, 0) + 1
        now = time.monotonic()
        if now - self._last_warning_t.get(what, -math.inf) >= _WARN_EVERY_S:
            self._last_warning_t[what] = now
            log.warning(
                "monitor: dropped a bad %s (%d so far): %s", what, self.rejected[what], reason
            )

    # -- output -------------------------------------------------------------------------
    def blocked_slice(self, t1_deg: float) -> dict[str, Any] | None:
        """The θ2–θ3 slice of the BLOCKED units at the grid node nearest `t1_deg`.

        Rows are θ2 from its lower limit up, each a string of "0"/"1" over θ3 from its lower
        limit up (compact JSON a canvas draws pixel by pixel).
        """
        world = self.world
        if world is None:
            return None
        i1 = int(world.grid.nearest((t1_deg, LOWER_DEG[1], LOWER_DEG[2]))[0][0])
        plane = world.units[i1]
        return {
            "t1_deg": float(world.grid.axis_deg(0)[i1]),
            "step_deg": world.step_deg,
            "t2_range_deg": [LOWER_DEG[1], UPPER_DEG[1]],
            "t3_range_deg": [LOWER_DEG[2], UPPER_DEG[2]],
            "rows": ["".join("1" if b else "0" for b in row) for row in plane],
            "blocked_in_slice": int(plane.sum()),
            "blocked_total": int(world.units.sum()),
        }

    def snapshot(self) -> dict[str, Any]:
        """Everything the page draws, as JSON-ready values (one WebSocket text message)."""
        state = self.state
        arm: dict[str, Any] | None = None
        if state is not None:
            arm = {
                "q_deg": _rounded(state.q_deg),
                "target_deg": _rounded(state.target_deg),
                "points_mm": arm_points(state.q_deg),
                "mode": state.mode,
                "path_id": state.path_id,
                "move": state.move,
                "t": state.t,
            }
        camera = self.calibration
        if self.frame is not None:
            camera = camera.for_resolution(self.frame.width, self.frame.height)
        obstacles = [
            {
                "name": o.name,
                "kind": o.kind,
                "outline_mm": o.outline_mm,
                "outline_px": [_rounded(p, 1) for p in camera.mm_to_px(o.outline_mm)],
            }
            for o in self.obstacles.values()
        ]
        report = self.recorder.report()
        return {
            "type": "state",
            "t": time.time(),
            "alive": dict(self.alive),
            "arm": arm,
            "path": {
                "path_id": self.locus_path_id,
                "task_id": self.locus_task_id,
                "moves": self.locus_moves,
            },
            "obstacles": obstacles,
            "camera": {
                "width_px": camera.width_px,
                "height_px": camera.height_px,
                "bounds_mm": list(camera.bounds_mm),
                "frames_seen": self.frames_seen,
                "frame_seq": self.frame.seq if self.frame is not None else None,
            },
            "slice": self.blocked_slice(state.q_deg[0]) if state is not None else None,
            "replans": report["replans"][-10:],
            "replan_latency_ms_max": report["replan_latency_ms_max"],
            "collisions": len(report["collisions"]),
            "events": list(self.events),
            "counts": dict(sorted(self.counts.items())),
            "rejected": dict(self.rejected),
        }
