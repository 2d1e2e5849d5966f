"""The supervisory level (§3.3, §6.5, §7.3–7.4): what the arm should be doing, cycle by cycle.

`Supervisor.cycle(counts, dt_s)` is called once per servo cycle with the calibrated
encoder counts and returns the three DAC bytes; everything that happens in between
(a locus accepted, a move begun or passed, the arm about to enter the camera's area,
a collision) goes out as protocol messages through `emit`, which never blocks.

The work, in order of precedence:

* **stopped** (STOP from the planner, or the §7.4b collision rule): zero drive until a
  new locus arrives;
* **holding**: servo on a fixed point — after ENVIRONMENT-CHANGED when the next
  motion would enter the camera's area, when the planner's liveliness went mid-motion
  (after finishing the current move), or on an empty locus;
* **following** a locus: move by move; NEW-DEMAND as each destination is generated,
  VIA-POINT as each is passed (the goal too, within the goal tolerance);
* **idle task** (§6.5): the waist swings across its range; after a path the arm first
  retraces its trail — every configuration it passed since it set out, through every
  locus it followed (a task's repetitions and re-plans) — back to the first one inside
  the idle task's waist range, then resumes the swing.  The straight move into the swing
  is made only if it stays out of the camera's area or inside that waist range (the idle
  region is free of obstacles by design); otherwise the arm holds.

Moves of the idle task and of the retrace are announced with NEW-DEMAND too (path_id
0), because the overseer takes any current transient without a new demand for a
collision (§7.4c).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from cell.robot import COUNTS_PER_DEG, PARK_DEG, in_limits
from protocol.messages import (
    ArmMode,
    Collision,
    LutChange,
    Message,
    MoveFlags,
    NewDemand,
    Q,
    RobotEntering,
    RobotLeaving,
    State,
    ViaPoint,
)
from protocol.transfer import Locus
from services.controller.config import ControllerConfig
from services.controller.luts import Selection, StrategicLevel, TableKind
from services.controller.safety import CollisionDetector
from services.controller.servo import ZERO_DACS, JointServo

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
WorkArea = Callable[[FloatArray], BoolArray]

CPD = np.asarray(COUNTS_PER_DEG, dtype=np.float64)
_LOOKAHEAD_SAMPLES = 6
_IDLE_ENTRY_MARGIN_DEG = 2.0
"""A retrace ends at the first trail point this far inside the idle waist range."""


class Purpose(StrEnum):
    """Why a move is made."""

    PARK = "park"
    PATH = "path"
    RETRACE = "retrace"
    IDLE = "idle"


@dataclass(frozen=True, slots=True)
class Move:
    """One destination for the three joints.

    Args:
        target_counts: calibrated counts. Shape (3,).
        flags: the §7.3 flag byte.
        speed: cap on the drive (fraction of full).
        number: move number within its locus (or a running count for the idle task).
        path_id: the locus (0 for park, retrace and idle moves).
        final: the goal: reached within the goal tolerance, settled.
        purpose: why.
    """

    target_counts: IntArray
    flags: MoveFlags
    speed: float
    number: int
    path_id: int
    final: bool
    purpose: Purpose

    @property
    def target_deg(self) -> Q:
        """The destination in degrees."""
        q = self.target_counts / CPD
        return (float(q[0]), float(q[1]), float(q[2]))


def to_counts(q_deg: Q | FloatArray) -> IntArray:
    """Degrees → calibrated counts (rounded)."""
    counts: IntArray = np.rint(np.asarray(q_deg, dtype=np.float64) * CPD).astype(np.int64)
    return counts


def _q(values: FloatArray) -> Q:
    return (float(values[0]), float(values[1]), float(values[2]))


@dataclass(slots=True)
class SupervisorStats:
    """Counters for the report and the tests."""

    loci_accepted: int = 0
    loci_rejected: int = 0
    lut_changes: int = 0
    lut_changes_rejected: int = 0
    via_points: int = 0
    collisions: int = 0
    stops: int = 0
    env_changes: int = 0
    env_holds: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        """Count one rejected input under `reason`."""
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


class Supervisor:
    """The supervisory and strategic levels over the joint servo, one call per cycle.

    Args:
        cfg: the controller configuration.
        work_area: configurations (n, 3) deg → whether the arm is over the camera's field (n,).
        emit: hands an outgoing message to the bus; must not block.
        now: controller time, seconds since the epoch.
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        work_area: WorkArea,
        emit: Callable[[Message], None],
        now: Callable[[], float],
    ) -> None:
        self._cfg = cfg
        self._work_area = work_area
        self._emit = emit
        self._now = now
        servo = cfg.servo
        self._laws = servo.laws()
        st = cfg.strategy
        self.strategic = StrategicLevel(
            self._laws, servo.full_speed_cpp(), st.creep, st.low_gain, st.pass_creep
        )
        signs = servo.joint_values("dac_sign")
        self.servo = JointServo(
            (int(signs[0]), int(signs[1]), int(signs[2])),
            servo.period_s,
            servo.joint_values("prop_band_counts"),
            (
                self._laws[0].dead_band_counts,
                self._laws[1].dead_band_counts,
                self._laws[2].dead_band_counts,
            ),
            servo.joint_values("ki_per_count_s"),
            servo.joint_values("bias_max"),
        )
        self.detector = CollisionDetector(cfg.safety, COUNTS_PER_DEG)
        self.stats = SupervisorStats()
        self._decel_cpp2 = np.array([law.decel_cpp2 for law in self._laws])
        self.state_every = max(1, round(servo.rate_hz / cfg.telemetry.state_rate_hz))
        self._cycles = 0

        self.mode = ArmMode.CALIBRATING
        self.path_id = 0
        self._task_id: int | None = None
        self._locus: Locus | None = None
        self._plan: deque[Move] = deque()
        self._move: Move | None = None
        self._selection: Selection = self.strategic.select(0, MoveFlags.VITAL, final=True)
        self._direction = np.ones(3)
        self._latched = np.zeros(3, dtype=bool)
        self._hold_counts: IntArray | None = None
        self._stopped = False
        self._env_hold = False
        self._finish_then_hold = False
        self._in_area = False
        self._idle_number = 0
        self._idle_side = 1
        # configurations (counts) the arm passed since it left the idle task, in order:
        # reversed, the way back to it (empty while in the idle task); and whether the
        # arm set out from the straight move to park (then the way back finishes that move)
        self._trail: list[IntArray] = []
        self._trail_from_park = False
        self._shutting_down = False
        self.counts = np.zeros(3, dtype=np.int64)
        self.dacs: tuple[int, int, int] = ZERO_DACS

    # ------------------------------------------------------------------ inputs

    @property
    def q_deg(self) -> Q:
        """The arm's configuration at the last cycle."""
        return _q(self.counts / CPD)

    @property
    def move_number(self) -> int:
        """The current move's number (0 when none)."""
        return self._move.number if self._move is not None else 0

    @property
    def env_hold(self) -> bool:
        """ENVIRONMENT-CHANGED seen and no new locus since."""
        return self._env_hold

    def start(self, counts: IntArray) -> None:
        """Begin after calibration: park (if configured), then the idle task."""
        self.counts = counts.copy()
        self._in_area = bool(self._work_area(self.counts[np.newaxis, :] / CPD)[0])
        if self._cfg.calibration.park:
            self._plan.append(
                Move(to_counts(PARK_DEG), MoveFlags.VITAL, 0.5, 0, 0, True, Purpose.PARK)
            )
        self._next_move()

    def accept_locus(self, locus: Locus) -> bool:
        """A complete, intact trajectory transfer: follow it from its first move.

        A locus with a configuration outside the joint limits or a bad speed is
        refused whole (logged, counted); nothing changes.  An empty locus means
        "no trajectory": the arm holds where it is.
        """
        q = np.array([m.q_deg for m in locus.moves], dtype=np.float64).reshape(-1, 3)
        speeds = np.array([m.speed for m in locus.moves], dtype=np.float64)
        if q.size and (not np.all(np.isfinite(q)) or not np.all(in_limits(q))):
            return self._refuse_locus(locus, "configuration outside the joint limits")
        if np.any(~(speeds > 0) | (speeds > 1)):
            return self._refuse_locus(locus, "move speed outside (0, 1]")
        if self._task_id is not None and locus.task_id != self._task_id:
            self.strategic.clear_changes()
        self._task_id = locus.task_id
        self.stats.loci_accepted += 1
        # where the arm sets out from, or leaves the superseded locus or its way back
        if not self._trail:
            self._trail_from_park = self._move is not None and self._move.purpose is Purpose.PARK
        self._trail.append(self.counts.copy())
        self._locus = locus
        self.path_id = locus.path_id
        self._stopped = self._env_hold = self._finish_then_hold = False
        self._hold_counts = None
        self.detector.reset()
        n = len(locus.moves)
        self._plan = deque(
            Move(
                to_counts(m.q_deg),
                MoveFlags(m.flags),
                m.speed,
                i,
                locus.path_id,
                i == n - 1,
                Purpose.PATH,
            )
            for i, m in enumerate(locus.moves)
        )
        self._move = None
        log.info("locus %d accepted: %d moves (task %d)", locus.path_id, n, locus.task_id)
        if n == 0:
            self._hold_here("empty locus")
        else:
            self._next_move()
        self.send_state()
        return True

    def _refuse_locus(self, locus: Locus, why: str) -> bool:
        self.stats.loci_rejected += 1
        self.stats.reject(why)
        log.warning("locus %d refused: %s", locus.path_id, why)
        return False

    def lut_change(self, msg: LutChange) -> bool:
        """Record a §7.3 table change; applies at once if it names the current move."""
        try:
            self.strategic.note_change(msg.move, msg.joint, int(msg.flags), msg.gain, msg.creep)
        except ValueError as err:
            self.stats.lut_changes_rejected += 1
            self.stats.reject("bad lut-change")
            log.warning("lut-change refused: %s", err)
            return False
        self.stats.lut_changes += 1
        move = self._move
        if move is not None and move.purpose is Purpose.PATH and move.number == msg.move:
            self._select_tables(move)
        return True

    def environment_changed(self) -> None:
        """Vision saw a change: keep the arm out of the camera's area until a new locus."""
        self.stats.env_changes += 1
        self._env_hold = True
        log.info("environment changed: keeping out of the camera area until a new locus")

    def stop(self, reason: str) -> None:
        """STOP from the planner: zero drive until a new locus."""
        self.stats.stops += 1
        self._stop(f"stop: {reason}")

    def planner_alive(self, alive: bool) -> None:
        """The planner's liveliness changed; lost mid-path: finish this move, then hold."""
        if not alive and self._cfg.safety.watch_planner and self._move is not None:
            if self._move.purpose is Purpose.PATH:
                log.warning(
                    "planner lost mid-path: finishing move %d, then holding", self._move.number
                )
                self._finish_then_hold = True

    def park_for_shutdown(self) -> bool:
        """Shutdown: drive straight to park and stay there; False (hold) when that is unsafe.

        Unsafe: the arm is stopped, faulted or calibrating, or the straight joint-space move
        to park would cross the camera's area (where obstacles are) outside the waist range
        of the idle task (which is free of obstacles by design, §6.5).
        """
        if self._stopped or self.mode in (ArmMode.CALIBRATING, ArmMode.FAULT):
            return False
        park = to_counts(PARK_DEG)
        if not self._straight_is_safe(park):
            self._hold_here("shutdown: the way to park crosses the camera area")
            return False
        self._shutting_down = True
        self._finish_then_hold = False
        self._env_hold = False
        self._plan.clear()
        self._move = None
        self._plan.append(Move(park, MoveFlags.VITAL, 0.5, 0, 0, True, Purpose.PARK))
        self._next_move()
        return True

    def fault(self, reason: str) -> None:
        """An unhandled fault: zero drive, mode fault (the app writes the DACs)."""
        log.error("fault: %s", reason)
        self._stopped = True
        self.mode = ArmMode.FAULT
        self.dacs = ZERO_DACS

    # ------------------------------------------------------------------ the cycle

    def cycle(self, counts: IntArray, dt_s: float) -> tuple[int, int, int]:
        """One servo cycle: the calibrated counts in, the DAC bytes out."""
        self._cycles += 1
        self.counts = counts.copy()
        if self._stopped:
            self.servo.reset()
            self.dacs = ZERO_DACS
        else:
            self.dacs = self._drive(counts, dt_s)
        if self._cycles % self.state_every == 0:
            self.send_state()
        return self.dacs

    def _drive(self, counts: IntArray, dt_s: float) -> tuple[int, int, int]:
        rate = self.servo.rate_cpp(counts, dt_s)
        self._watch_area(counts, rate)
        move = self._move
        if self._hold_counts is not None or move is None:
            target = self._hold_counts if self._hold_counts is not None else counts
            stack, direction, limit = self.strategic.optimum, np.ones(3), 1.0
        else:
            target, stack, direction, limit = (
                move.target_counts,
                self._selection.stack,
                self._direction,
                move.speed,
            )
        out = self.servo.step(counts, target, direction, stack, dt_s, limit)
        joint = self.detector.update(self._now(), counts, out.error_counts)
        if joint is not None:
            self._collision(joint, out.error_counts)
            return ZERO_DACS
        if move is not None and self._hold_counts is None:
            self._check_arrival(move, out.error_counts, rate)
        return out.dacs

    def _watch_area(self, counts: IntArray, rate_cpp: FloatArray) -> None:
        """ROBOT-ENTERING / -LEAVING from the predicted stopping configuration; the env hold."""
        q = counts / CPD
        stop_counts = rate_cpp * np.abs(rate_cpp) / (2.0 * self._decel_cpp2) * 1.5
        stop_counts += np.sign(rate_cpp) * self._cfg.servo.via_tol_counts
        f = np.linspace(0.0, 1.0, _LOOKAHEAD_SAMPLES)[:, np.newaxis]
        samples = q + f * (stop_counts / CPD)
        inside = self._work_area(samples)
        now_in, ahead_in = bool(inside[0]), bool(np.any(inside))
        if self._env_hold and not now_in and ahead_in and self._hold_counts is None:
            self.stats.env_holds += 1
            self._hold_here("environment changed: next motion would enter the camera area")
        if self._hold_counts is not None:
            ahead_in = now_in  # braking onto a point outside: only a real entry counts
        if ahead_in and not self._in_area:
            self._in_area = True
            self._emit(RobotEntering(q_deg=_q(q)))
        elif not ahead_in and self._in_area:
            self._in_area = False
            self._emit(RobotLeaving(q_deg=_q(q)))

    def _check_arrival(self, move: Move, error: IntArray, rate_cpp: FloatArray) -> None:
        tol = self._cfg.servo.goal_tol_counts if move.final else self._cfg.servo.via_tol_counts
        within = np.abs(error) <= tol
        if move.final:
            if not np.all(within & (np.abs(rate_cpp) <= self._cfg.servo.settle_cpp)):
                return
        else:
            self._latched |= within
            if not np.all(self._latched):
                return
        self._complete(move)

    # ------------------------------------------------------------------ moves

    def _complete(self, move: Move) -> None:
        t = self._now()
        if move.purpose is Purpose.PATH:
            self.stats.via_points += 1
            self._emit(ViaPoint(move.path_id, move.number, move.flags, self.q_deg, t))
            self._trail.append(move.target_counts)
        elif move.purpose is Purpose.RETRACE:
            del self._trail[move.number + 1 :]  # back at trail[number] (-1: at park)
        self._move = None
        if self._finish_then_hold:
            self._finish_then_hold = False
            self._hold_at(move.target_counts, "planner lost: move finished, holding")
            return
        if (
            self._env_hold
            and self._in_area
            and move.purpose in (Purpose.PATH, Purpose.RETRACE, Purpose.IDLE)
        ):
            self._hold_at(
                move.target_counts, "environment changed: move finished inside the area, holding"
            )
            return
        if move.purpose is Purpose.PATH and move.final:
            self._plan_retrace()
        self._next_move()

    def _next_move(self) -> None:
        if not self._plan:
            self._plan_idle()
        if not self._plan:
            self.mode = (
                ArmMode.PARKED
                if np.all(
                    np.abs(self.counts - to_counts(PARK_DEG)) <= self._cfg.servo.via_tol_counts
                )
                else ArmMode.HOLDING
            )
            self._hold_counts = self.counts.copy()
            return
        move = self._plan.popleft()
        self._move = move
        self._hold_counts = None
        delta = move.target_counts - self.counts
        self._direction = np.where(delta >= 0, 1.0, -1.0)
        self._select_tables(move)
        self.mode = {
            Purpose.PARK: ArmMode.CALIBRATING,
            Purpose.PATH: ArmMode.FOLLOWING,
            Purpose.RETRACE: ArmMode.IDLE,
            Purpose.IDLE: ArmMode.IDLE,
        }[move.purpose]
        self._emit(NewDemand(move.path_id, move.number, move.flags, move.target_deg, self._now()))

    def _select_tables(self, move: Move) -> None:
        if move.purpose is Purpose.PATH:
            self._selection = self.strategic.select(
                move.number, int(move.flags), move.final, self._continues(move)
            )
        else:
            self._selection = self.strategic.select(move.number, int(MoveFlags.VITAL), move.final)
        self._latched = self._selection.latch_at_start.copy()
        changed = [k.value for k in self._selection.kinds if k is not TableKind.OPTIMUM]
        if changed:
            log.debug("move %d tables %s", move.number, [k.value for k in self._selection.kinds])

    def _continues(self, move: Move) -> BoolArray:
        """Per joint: does the next move go on in the same direction (beyond the via tolerance)?"""
        tol = self._cfg.servo.via_tol_counts
        now = move.target_counts - self.counts
        nxt = self._plan[0].target_counts - move.target_counts if self._plan else np.zeros(3)
        same: BoolArray = (np.abs(now) > tol) & (np.abs(nxt) > tol) & (np.sign(now) == np.sign(nxt))
        return same

    def _in_idle_range(self, counts: IntArray) -> bool:
        """Inside the idle task's waist range by `_IDLE_ENTRY_MARGIN_DEG` (so the arm, which
        passes a retrace point within the via tolerance, is still inside when it gets there)."""
        waist, margin = self._cfg.idle.waist_deg, _IDLE_ENTRY_MARGIN_DEG
        return bool(waist[0] + margin <= counts[0] / CPD[0] <= waist[1] - margin)

    def _straight_is_safe(self, target: IntArray) -> bool:
        """Whether the straight joint-space move from here to `target` keeps out of the
        camera's area (where obstacles are) outside the idle task's waist range (free of
        obstacles by design, §6.5)."""
        along = self.counts + np.linspace(0.0, 1.0, 33)[:, np.newaxis] * (target - self.counts)
        q = along / CPD
        waist = self._cfg.idle.waist_deg
        risky = self._work_area(q) & ((q[:, 0] < waist[0]) | (q[:, 0] > waist[1]))
        return not bool(np.any(risky))

    def _plan_retrace(self) -> None:
        """After the goal: back along the trail (clear when planned) to the idle range.

        Loops are cut: where the trail came back to a configuration it had passed before
        (a repetition returning to its via point), the way back goes on from the earlier
        visit.  A retrace move's number is the trail index it returns to, so a locus that
        comes during the retrace continues the trail from where the arm got back to.
        """
        if not self._cfg.idle.enabled:
            self._trail = []  # no way back is needed: the arm holds at the goal
            return
        trail = np.array(self._trail, dtype=np.int64).reshape(-1, 3)
        tol = self._cfg.servo.via_tol_counts
        j = len(trail) - 1  # the goal: the arm is there
        while j > 0:
            same = np.flatnonzero(np.all(np.abs(trail[:j] - trail[j]) <= tol, axis=1))
            if same.size:
                j = int(same[0])  # the same configuration, visited earlier: no move
            if j == 0 or self._in_idle_range(trail[j]):
                break
            j -= 1
            self._plan.append(Move(trail[j], MoveFlags.VITAL, 1.0, j, 0, False, Purpose.RETRACE))
        if j == 0 and self._trail_from_park and not self._in_idle_range(trail[0]):
            # back where the locus found it on its straight way to park: finish that move
            park = to_counts(PARK_DEG)
            self._plan.append(Move(park, MoveFlags.VITAL, 0.5, -1, 0, False, Purpose.RETRACE))
        self.path_id = 0

    def _plan_idle(self) -> None:
        idle = self._cfg.idle
        if not idle.enabled or self._shutting_down or self._env_hold and self._in_area:
            return
        waist = idle.waist_deg[1] if self._idle_side < 0 else idle.waist_deg[0]
        target = to_counts((waist, *idle.pose_deg))
        if not self._straight_is_safe(target):
            if self.mode is not ArmMode.HOLDING:
                log.warning("no clear way into the idle task from %s: holding", self.q_deg)
            return
        self._idle_side = -self._idle_side
        self._idle_number += 1
        self._trail = []
        self._plan.append(
            Move(target, MoveFlags.VITAL, 1.0, self._idle_number, 0, False, Purpose.IDLE)
        )

    def _hold_here(self, why: str) -> None:
        self._hold_at(self.counts, why)

    def _hold_at(self, counts: IntArray, why: str) -> None:
        log.info("holding at %s: %s", _q(counts / CPD), why)
        self._hold_counts = counts.copy()
        self._move = None
        self._plan.clear()
        self.mode = ArmMode.HOLDING

    def _stop(self, why: str) -> None:
        log.warning("arm stopped: %s", why)
        self._stopped = True
        self._move = None
        self._plan.clear()
        self._hold_counts = None
        self.mode = ArmMode.STOPPED
        self.servo.reset()
        self.detector.reset()
        self.dacs = ZERO_DACS
        self.send_state()

    def _collision(self, joint: int, error: IntArray) -> None:
        self.stats.collisions += 1
        speed = float(self.detector.last_speed_deg_s[joint])
        n = self._cfg.safety.readings
        reason = f"joint {joint}: {speed:.2f} deg/s, error {int(error[joint])} counts, {n} readings"
        self._emit(Collision("controller", joint, self.q_deg, self._now(), reason))
        self._stop(f"collision, {reason}")

    def send_state(self) -> None:
        """Emit one STATE (telemetry, and at once on accepting a locus)."""
        target = (
            self._move.target_deg
            if self._move is not None
            else (_q(self._hold_counts / CPD) if self._hold_counts is not None else self.q_deg)
        )
        self._emit(
            State(
                t=self._now(),
                q_deg=self.q_deg,
                target_deg=target,
                dacs=self.dacs,
                mode=self.mode.value,
                path_id=self.path_id,
                move=self.move_number,
            )
        )
