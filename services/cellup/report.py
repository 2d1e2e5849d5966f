"""What the cell did, reconstructed from its protocol traffic: re-plans, moves, collisions.

The recorder listens like any operator on `workcell/<cell>/**`; it never asks a daemon
anything.  Definitions (where the issue was silent, these are our decisions):

- a **re-plan** opens at vision's ENVIRONMENT-CHANGED (its `frame_t` is the first camera
  frame that showed the change).  Its path is the first trajectory locus the planner sends
  the controller *after* vision's BLOCKED transfer for that change is complete (the planner
  may re-plan at ENVIRONMENT-CHANGED already, on the old world: that locus does not avoid
  the new obstacle, so it does not count).  It closes at the first controller STATE with
  that path_id (or a later one): `latency_ms` = STATE.t − frame_t.  `eof_latency_ms` is
  measured to the moment the operator saw that locus complete on the wire.  A change that
  comes while no task is running is answered by the next TASK's plan, not by a re-plan:
  it is kept with `by_task` true and no latency.
- a **move** is one trajectory locus (path_id > 0) the controller started: from the
  NEW-DEMAND of its first move to the VIA-POINT of its final move (`duration_s`);
  `goal_reached` is true when that final VIA-POINT arrived, false when the locus was
  superseded (`superseded_by`) or the run ended first.
- **collisions** are the sim's ground truth: each SIM-EVENT kind "collision" heard from
  the sim (`source` "sim-event"; a SIM-EVENT another party sends is counted, never taken
  for ground truth), and, reconciled at the end against the sim's own contact file
  (`reconcile`), every contact of that file no SIM-EVENT announced (`source`
  "contact-file": its message was lost, e.g. put while the router was down).  Any
  COLLISION the controller or planner reported is kept apart as `detected_collisions`.
- **watchdog_trips** are the sim's drive watchdog trips (SIM-EVENT "watchdog-tripped": the
  controller stopped writing its DACs for ~3 periods and the drive was cut), and
  **controller_counters** the last STATE's cumulative `missed_cycles`, `overruns` and
  `watchdog_trips` (what the controller itself counted).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from protocol.keys import Key
from protocol.messages import (
    AllClear,
    Collision,
    EndOfFile,
    EnvironmentChanged,
    Message,
    MotorCurrents,
    NewDemand,
    SimEvent,
    State,
    Task,
    TaskResult,
    ViaPoint,
)

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Replan:
    """One obstacle event and how long the cell took to act on it."""

    seq: int
    reason: str
    frame_t: float
    old_path_id: int
    changed_t: float = 0.0
    world_t: float | None = None
    new_path_id: int | None = None
    latency_ms: float | None = None
    eof_latency_ms: float | None = None
    by_task: bool = False
    answer: Move | None = field(default=None, repr=False, compare=False)


@dataclass(slots=True)
class Move:
    """One trajectory locus as the controller executed it."""

    path_id: int
    moves: int | None = None
    goal_deg: tuple[float, float, float] | None = None
    path_deg: tuple[tuple[float, float, float], ...] = ()
    start_t: float | None = None
    end_t: float | None = None
    final_q_deg: tuple[float, float, float] | None = None
    last_q_deg: tuple[float, float, float] | None = None
    goal_reached: bool = False
    superseded_by: int | None = None

    @property
    def duration_s(self) -> float | None:
        """Motion time from the first NEW-DEMAND to the final VIA-POINT."""
        if self.start_t is None or self.end_t is None:
            return None
        return self.end_t - self.start_t


@dataclass(slots=True)
class Trace:
    """Joint angles and motor currents over time, for the report's plot."""

    state_t: list[float] = field(default_factory=list)
    q_deg: list[tuple[float, float, float]] = field(default_factory=list)
    currents_t: list[float] = field(default_factory=list)
    currents_a: list[tuple[float, float, float]] = field(default_factory=list)
    max_samples: int = 200_000

    def add_state(self, msg: State) -> None:
        """Keep one controller STATE sample (bounded)."""
        if len(self.state_t) < self.max_samples:
            self.state_t.append(msg.t)
            self.q_deg.append(msg.q_deg)

    def add_currents(self, msg: MotorCurrents) -> None:
        """Keep a batch of motor-current samples (bounded)."""
        room = self.max_samples - len(self.currents_t)
        rows = msg.samples[: max(room, 0)]
        self.currents_t += [msg.t0 + i / msg.rate_hz for i in range(len(rows))]
        self.currents_a += list(rows)


class Recorder:
    """Feeds on (key, message) pairs and keeps the report.  Pure logic: no I/O."""

    def __init__(self) -> None:
        self.replans: list[Replan] = []
        self.history: list[Move] = []
        """Every locus in the order it was sent (a restarted planner may reuse a path_id)."""
        self.moves: dict[int, Move] = {}
        """The latest locus for each path_id: where NEW-DEMAND / VIA-POINT markers go."""
        self.collisions: list[dict[str, Any]] = []
        self.watchdog_trips: list[dict[str, Any]] = []
        self.controller_counters: dict[str, int] = {}
        self.detected_collisions: list[dict[str, Any]] = []
        self.task_results: list[dict[str, Any]] = []
        self.counts: dict[str, int] = {}
        self.trace = Trace()
        self.controller_path_id = 0
        self.controller_mode = ""
        self.all_clear_t: list[float] = []

    def locus(
        self, path_id: int, path_deg: Sequence[tuple[float, float, float]], rx_t: float
    ) -> None:
        """A complete trajectory locus went to the controller (the console reassembles it)."""
        move = self.moves[path_id] = Move(path_id)
        self.history.append(move)
        move.path_deg = tuple(path_deg)
        move.moves, move.goal_deg = len(move.path_deg), move.path_deg[-1]
        for replan in self.replans:
            if replan.world_t is not None and replan.answer is None and not replan.by_task:
                replan.answer, replan.new_path_id = move, path_id
                replan.eof_latency_ms = (rx_t - replan.frame_t) * 1e3

    def offer(self, key: Key, msg: Message, rx_t: float) -> None:
        """Account for one message seen on the bus at wall-clock time `rx_t`."""
        name = f"{key.sender}>{key.recipient}:{key.code.value}"
        self.counts[name] = self.counts.get(name, 0) + 1
        if isinstance(msg, EnvironmentChanged) and key.recipient == "planner":
            self.replans.append(
                Replan(msg.seq, msg.reason, msg.frame_t, self.controller_path_id, rx_t)
            )
        elif isinstance(msg, Task):
            for replan in self.replans:
                if replan.answer is None:  # the next locus answers this task, not the change
                    replan.by_task = True
        elif isinstance(msg, AllClear) and key.recipient == "controller":
            self.all_clear_t.append(msg.frame_t)
        elif isinstance(msg, EndOfFile) and key.sender == "vision" and key.recipient == "planner":
            for replan in self.replans:
                if replan.world_t is None:
                    replan.world_t = rx_t  # the planner's world now includes the change
        elif isinstance(msg, State):
            self._on_state(msg)
        elif isinstance(msg, NewDemand):
            move = self._move(msg.path_id)
            if move.start_t is None and msg.path_id > 0:
                move.start_t = msg.t
        elif isinstance(msg, ViaPoint):
            self._on_via(msg)
        elif isinstance(msg, SimEvent) and key.sender == "sim" and msg.kind == "collision":
            self.collisions.append({"t": msg.t, **msg.detail, "source": "sim-event"})
        elif isinstance(msg, SimEvent) and key.sender == "sim" and msg.kind == "watchdog-tripped":
            self.watchdog_trips.append({"t": msg.t, **msg.detail})
        elif isinstance(msg, Collision):
            self.detected_collisions.append(asdict(msg))
        elif isinstance(msg, TaskResult):
            self.task_results.append(
                {
                    "task_id": msg.task_id,
                    "ok": msg.ok,
                    "reason": msg.reason,
                    "plan_ms": msg.plan_ms,
                    "motion_time_s": msg.motion_time_s,
                    "via_points": len(msg.path_deg),
                }
            )
        elif isinstance(msg, MotorCurrents):
            self.trace.add_currents(msg)

    def reconcile(self, contacts: Sequence[Mapping[str, Any]]) -> int:
        """Add the sim's own contacts (its contact file's records, `sim.contacts`) that no
        SIM-EVENT announced; how many were added.  Calling it again adds nothing twice.

        A contact is the same one when its obstacle, simulated start time and configuration
        agree (a restarted sim's clock starts at 0 again, so the time alone is not enough).
        """
        known = {_contact_key(c) for c in self.collisions}
        added = 0
        for contact in contacts:
            try:
                key = _contact_key(contact)
            except (KeyError, TypeError, ValueError) as err:
                log.warning("not a contact record: %r (%s)", contact, err)
                continue
            if key not in known:
                known.add(key)
                self.collisions.append({**contact, "source": "contact-file"})
                added += 1
        if added:
            self.collisions.sort(key=lambda c: float(c.get("t", 0.0)))
            log.warning(
                "%d contact(s) of the sim's contact file never arrived as SIM-EVENTs", added
            )
        return added

    def _on_state(self, msg: State) -> None:
        self.trace.add_state(msg)
        self.controller_mode = msg.mode
        self.controller_counters = {
            "missed_cycles": msg.missed_cycles,
            "overruns": msg.overruns,
            "watchdog_trips": msg.watchdog_trips,
        }
        current = self.moves.get(msg.path_id)
        if current is not None:
            current.last_q_deg = msg.q_deg
        for replan in self.replans:
            if replan.latency_ms is None and replan.answer is not None and current is not None:
                # the answering locus, or one sent after it (path_ids restart with the planner)
                if self.history.index(current) >= self.history.index(replan.answer):
                    replan.latency_ms = (msg.t - replan.frame_t) * 1e3
        if msg.path_id == self.controller_path_id:
            return
        previous = self.moves.get(self.controller_path_id)
        self.controller_path_id = msg.path_id
        if msg.path_id > 0 and previous is not None and not previous.goal_reached:
            previous.superseded_by = msg.path_id

    def _move(self, path_id: int) -> Move:
        """The latest locus with this path_id (one is made for markers of an unseen locus)."""
        if path_id not in self.moves:
            self.moves[path_id] = Move(path_id)
            self.history.append(self.moves[path_id])
        return self.moves[path_id]

    def _on_via(self, msg: ViaPoint) -> None:
        move = self._move(msg.path_id)
        if move.moves is not None and msg.move == move.moves - 1:
            move.end_t, move.final_q_deg = msg.t, msg.q_deg
            move.goal_reached = True

    def report(self) -> dict[str, Any]:
        """The JSON summary of `workcell up --report`."""
        moves = []
        for move in self.history:
            if move.path_id <= 0 or move.start_t is None:
                continue  # path 0 is the controller's own simulated task (§6.5)
            error = _max_error(move.goal_deg, move.final_q_deg)
            moves.append(
                {
                    "path_id": move.path_id,
                    "moves": move.moves,
                    "path_deg": move.path_deg,
                    "goal_deg": move.goal_deg,
                    "goal_reached": move.goal_reached,
                    "duration_s": move.duration_s,
                    "goal_error_deg": error,
                    "last_error_deg": _max_error(move.goal_deg, move.last_q_deg),
                    "superseded_by": move.superseded_by,
                }
            )
        replans = [{k: v for k, v in asdict(r).items() if k != "answer"} for r in self.replans]
        latencies = [r.latency_ms for r in self.replans if r.latency_ms is not None]
        return {
            "replans": replans,
            "replan_latency_ms_max": max(latencies) if latencies else None,
            "moves": moves,
            "collisions": self.collisions,
            "watchdog_trips": self.watchdog_trips,
            "controller_counters": self.controller_counters,
            "all_clear_t": self.all_clear_t,
            "detected_collisions": self.detected_collisions,
            "task_results": self.task_results,
            "message_counts": dict(sorted(self.counts.items())),
        }


def _contact_key(contact: Mapping[str, Any]) -> tuple[str, float, tuple[float, ...]]:
    """What identifies one contact episode in a SIM-EVENT's detail or a contact record."""
    q = tuple(round(float(v), 6) for v in contact["q_deg"])
    return str(contact["obstacle"]), round(float(contact["t_sim_s"]), 9), q


def _max_error(goal: Sequence[float] | None, q: Sequence[float] | None) -> float | None:
    """Largest joint error in degrees (None when either is unknown)."""
    if goal is None or q is None:
        return None
    return max(abs(a - b) for a, b in zip(goal, q, strict=True))
