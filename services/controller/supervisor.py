"""The supervisory level (§3.3, §6.5, §7.3–7.4): an explicit state machine over the arm.

`Supervisor.cycle(counts, dt_s)` is called once per servo cycle with the encoder counts
and returns the three DAC bytes; everything that happens in between (a locus accepted, a
move begun or passed, the arm about to enter the camera's area, a collision) goes out as
protocol messages through `emit`, which never blocks.

The state is `mode` (an `ArmMode`) and nothing else: every change goes through `_go`,
which checks it against `TRANSITIONS` and logs it.  Beside the mode the supervisor keeps
only data of the state it is in: the move being made (a hold is a move too, one that never
completes) and the moves planned after it.  The README has the state diagram.

Moves of the idle task and of the retrace are announced with NEW-DEMAND too (path_id 0),
because the overseer takes any current transient without a new demand for a collision
(§7.4c).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cell.robot import COUNTS_PER_DEG, PARK_DEG, counts_to_deg, deg_to_counts, in_limits
from protocol.errors import WorkcellError
from protocol.messages import (
    ArmMode,
    Collision,
    LutChange,
    Message,
    MoveFlags,
    NewDemand,
    Q,
    State,
    ViaPoint,
    as_q,
)
from protocol.transfer import Locus
from services.controller.area import AreaWatch
from services.controller.calibration import CalibrationError, Calibrator, Switches
from services.controller.config import ControllerConfig
from services.controller.coordination import SegmentTracker
from services.controller.locus_check import LocusCheck
from services.controller.luts import Selection, StrategicLevel, TableKind
from services.controller.moves import Move, Purpose, hold_at
from services.controller.safety import (
    CollisionDetector,
    EncoderPlausibility,
    FollowingGuard,
    OffCourse,
)
from services.controller.servo import ZERO_DACS, JointServo, measured_rate_cpp
from services.controller.trail import Trail

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
WorkArea = Callable[[FloatArray], BoolArray]

M = ArmMode
_ZERO_DRIVE = frozenset({M.STOPPED, M.FAULT})
STRAY_LOOKAHEAD_CYCLES = 5
"""A stray off course is harmless only if the arm is also free this many cycles ahead."""

TRANSITIONS: dict[ArmMode, frozenset[ArmMode]] = {
    M.CALIBRATING: frozenset({M.PARKING, M.IDLE, M.HOLDING, M.PARKED, M.FAULT}),
    M.PARKING: frozenset(
        {M.IDLE, M.HOLDING, M.PARKED, M.FOLLOWING, M.KEEPING_OUT, M.SHUTTING_DOWN, M.STOPPED}
    ),
    M.PARKED: frozenset({M.FOLLOWING, M.HOLDING, M.SHUTTING_DOWN, M.STOPPED}),
    M.IDLE: frozenset(
        {M.FOLLOWING, M.HOLDING, M.PARKED, M.KEEPING_OUT, M.SHUTTING_DOWN, M.STOPPED}
    ),
    M.FOLLOWING: frozenset(
        {M.IDLE, M.HOLDING, M.PARKED, M.KEEPING_OUT, M.FINISHING, M.SHUTTING_DOWN, M.STOPPED}
    ),
    M.KEEPING_OUT: frozenset({M.FOLLOWING, M.HOLDING, M.PARKED, M.SHUTTING_DOWN, M.STOPPED}),
    M.FINISHING: frozenset({M.FOLLOWING, M.HOLDING, M.SHUTTING_DOWN, M.STOPPED}),
    M.HOLDING: frozenset({M.FOLLOWING, M.SHUTTING_DOWN, M.STOPPED}),
    M.SHUTTING_DOWN: frozenset({M.PARKED, M.HOLDING, M.STOPPED}),
    M.STOPPED: frozenset({M.FOLLOWING, M.HOLDING, M.BACKING_OFF}),
    M.BACKING_OFF: frozenset({M.FOLLOWING, M.HOLDING, M.SHUTTING_DOWN, M.STOPPED}),
    M.FAULT: frozenset(),
}
"""Which mode may follow which (any mode may go to FAULT; a mode may stay as it is)."""

_MODE_OF: dict[Purpose, ArmMode] = {
    Purpose.PARK: M.PARKING,
    Purpose.PATH: M.FOLLOWING,
    Purpose.RETRACE: M.IDLE,
    Purpose.IDLE: M.IDLE,
    Purpose.BACK_OFF: M.BACKING_OFF,
}


class TransitionNotAllowed(WorkcellError):
    """A bug: the supervisor tried a mode change its table does not allow."""

    def __init__(self, old: ArmMode, new: ArmMode, why: str) -> None:
        self.old, self.new = old, new
        super().__init__(f"mode {old.value} -> {new.value} is not allowed ({why})")


@dataclass(slots=True)
class SupervisorStats:
    """Counters for the report and the tests."""

    loci_accepted: int = 0
    loci_rejected: int = 0
    loci_refused_by_world: int = 0
    lut_changes: int = 0
    lut_changes_rejected: int = 0
    via_points: int = 0
    collisions: int = 0
    stops: int = 0
    env_changes: int = 0
    env_holds: int = 0
    encoder_faults: int = 0
    following_errors: int = 0
    strays: int = 0
    recoveries: int = 0
    transitions: int = 0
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
        self.area = AreaWatch(
            work_area,
            emit,
            np.array([law.decel_cpp2 for law in self._laws]),
            np.asarray(servo.full_speed_cpp()),
            servo.via_tol_counts,
            servo.period_s,
            cfg.safety.area_min_interval_s,
        )
        safety = cfg.safety
        self.guard = FollowingGuard(
            safety.following_margin_mm, safety.readings * safety.reading_period_s
        )
        # brake first when the motion across a new move would use half the guard's allowance;
        # the leader waits for a follower that falls behind by 0.3 to 0.6 of it
        half = 0.5 * self.guard.allowance_deg * float(min(COUNTS_PER_DEG))
        self.tracker = SegmentTracker(self._laws, half, 1.2 * half) if servo.coordinated else None
        self._rate = np.zeros(3)
        self._coordinated = False
        self._move_adapted = False
        self._strayed_this_move = False
        self._last_counts: IntArray | None = None
        self.trail = Trail(cfg.idle, servo.via_tol_counts, work_area)
        self.world = LocusCheck()
        self.plausibility = EncoderPlausibility(cfg.safety.encoder_margin_deg)
        self.stats = SupervisorStats()
        self.state_every = max(1, round(servo.rate_hz / cfg.telemetry.state_rate_hz))
        self._cycles = 0

        self.mode = ArmMode.CALIBRATING
        self.path_id = 0
        self._task_id: int | None = None
        self._back_off_at: float | None = None
        """STOPPED after a collision: when to back off (None: stay stopped)."""
        self._back_off_until = 0.0
        """BACKING_OFF: stopped if not back by then (the way back is blocked too)."""
        self.resumable = False
        """STOPPED for a failing link (`stop(resumable=True)`): `resume` may hold again."""
        self._collisions_this_task = 0
        self._calibrator: Calibrator | None = None
        self._offsets = np.zeros(3, dtype=np.int64)
        self._move: Move | None = None
        self._plan: deque[Move] = deque()
        self._selection: Selection = self.strategic.select(0, MoveFlags.VITAL, final=True)
        self._direction = np.ones(3)
        self._latched = np.zeros(3, dtype=bool)
        self.counts = np.zeros(3, dtype=np.int64)
        self.dacs: tuple[int, int, int] = ZERO_DACS

    # ------------------------------------------------------------------ the state

    def _go(self, new: ArmMode, why: str) -> None:
        """The one place the mode changes: checked against `TRANSITIONS`, logged."""
        old = self.mode
        if new is old:
            return
        if new is not M.FAULT and new not in TRANSITIONS[old]:
            raise TransitionNotAllowed(old, new, why)
        self.stats.transitions += 1
        log.info("mode %s -> %s: %s", old.value, new.value, why)
        self.mode = new

    @property
    def q_deg(self) -> Q:
        """The arm's configuration at the last cycle."""
        return as_q(counts_to_deg(self.counts))

    @property
    def move_number(self) -> int:
        """The current move's number (0 when none)."""
        return self._move.number if self._move is not None else 0

    # ------------------------------------------------------------------ inputs

    def start(self, counts: IntArray, switches: Switches | None = None) -> None:
        """Begin with the first reading: calibrate (if configured), else check the reading.

        Without calibration the counters' power-up value is taken as zero, so a reading
        outside the joint limits (plus `safety.encoder_margin_deg`) means the zero is wrong:
        the supervisor faults and does not drive.

        Args:
            counts: the continuous encoder counts of the first reading. Shape (3,).
            switches: the limit switches at that reading (needed to calibrate).
        """
        self.counts = counts.copy()
        if self._cfg.calibration.enabled:
            if switches is None:
                raise ValueError("calibration needs the limit switches of the first reading")
            self._calibrator = Calibrator(
                self._cfg.calibration,
                self.servo,
                self.strategic.optimum,
                (counts, switches),
                self._cfg.servo.period_s,
                self.detector,
            )
            log.info("calibrating against the limit switches")
            return
        why = self.plausibility.implausible(self.counts)
        if why is not None:
            self.stats.encoder_faults += 1
            self.fault(
                f"not calibrating (--no-calibrate), but the first encoder readings cannot be "
                f"the arm's configuration: {why}; not driving (calibrate instead)"
            )
            return
        self._calibrated()

    def _calibrated(self) -> None:
        """Calibration done (or skipped): park (if configured), then the idle task."""
        self.area.reset(self.counts)
        if self._cfg.calibration.park:
            park = Move(deg_to_counts(PARK_DEG), purpose=Purpose.PARK, speed=0.5, final=True)
            self._plan.append(park)
        self._begin_next(self.counts, "calibrated")

    def accept_locus(self, locus: Locus) -> bool:
        """A complete, intact trajectory transfer: follow it from its first move.

        Refused whole, changing nothing (logged, counted): a configuration outside the joint
        limits, a bad speed, or a mode that takes no locus (calibrating, fault, shutting down).
        Refused whole and the arm holds: a segment into the bench or across a unit vision
        BLOCKED (`LocusCheck`).  An empty locus means "no trajectory": the arm holds.
        """
        q = np.array([m.q_deg for m in locus.moves], dtype=np.float64).reshape(-1, 3)
        speeds = np.array([m.speed for m in locus.moves], dtype=np.float64)
        if q.size and (not np.all(np.isfinite(q)) or not np.all(in_limits(q))):
            return self._refuse_locus(locus, "configuration outside the joint limits")
        if np.any(~(speeds > 0) | (speeds > 1)):
            return self._refuse_locus(locus, "move speed outside (0, 1]")
        if self.mode in (M.CALIBRATING, M.FAULT, M.SHUTTING_DOWN):
            return self._refuse_locus(locus, f"no locus while {self.mode.value}")
        if q.size:
            why = self.world.refusal(counts_to_deg(self.counts), q)
            if why is not None:
                self.stats.loci_refused_by_world += 1
                self._refuse_locus(locus, f"{why}")
                if self.mode not in _ZERO_DRIVE:
                    self._hold(self.counts, M.HOLDING, f"locus {locus.path_id} refused")
                self.send_state()
                return False
        if locus.task_id != self._task_id:
            self._collisions_this_task = 0
            if self._task_id is not None:
                self.strategic.clear_changes()
        self._task_id = locus.task_id
        self._back_off_at = None
        self.stats.loci_accepted += 1
        move = self._move
        on_way_to_park = move is not None and move.purpose is Purpose.PARK
        self.trail.set_out(self.counts, on_way_to_park)
        self.path_id = locus.path_id
        self.detector.reset()
        n = len(locus.moves)
        self._plan = deque(
            Move(
                deg_to_counts(m.q_deg),
                purpose=Purpose.PATH,
                number=i,
                flags=MoveFlags(m.flags),
                speed=m.speed,
                path_id=locus.path_id,
                final=i == n - 1,
            )
            for i, m in enumerate(locus.moves)
        )
        log.info("locus %d accepted: %d moves (task %d)", locus.path_id, n, locus.task_id)
        if n == 0:
            self._hold(self.counts, M.HOLDING, "empty locus")
        else:  # a new locus lifts a keep-out, a finishing move, a stop
            self._start_move(self._plan.popleft(), self.counts, M.FOLLOWING)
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
            if self._adapted(move):  # from now on, as its tables say
                self._move_adapted = True
                self._coordinated = False
                self.guard.release()
        return True

    def environment_changed(self) -> None:
        """Vision saw a change: keep the arm out of the camera's area until a new locus.

        Moving (parking, the idle task, a locus): keep-out.  Finishing a move without a
        planner: hold at once (nobody will re-plan).  Otherwise nothing moves anyway.
        """
        self.stats.env_changes += 1
        if self.mode in (M.PARKING, M.IDLE, M.FOLLOWING):
            self._go(M.KEEPING_OUT, "environment changed: out of the camera area until a locus")
        elif self.mode is M.FINISHING:
            self._hold(self.counts, M.HOLDING, "environment changed without a planner")
        else:
            log.info("environment changed (%s: nothing to keep out)", self.mode.value)

    def stop(self, reason: str, *, resumable: bool = False) -> None:
        """A failing link: zero drive until a new locus — or, if `resumable`, until `resume`
        (the app calls it once the link has been healthy for a while).

        While calibrating the encoder zero is not known yet, so a stop then is a fault.
        """
        self.stats.stops += 1
        if self.mode is M.CALIBRATING:
            self.fault(f"stop while calibrating: {reason}")
        elif self.mode is not M.FAULT:
            self._stop(f"stop: {reason}")
            self.resumable = resumable

    def resume(self, why: str) -> None:
        """After a resumable stop: servo on where the arm is now (holding); the planner
        re-plans its task from there."""
        if self.mode is M.STOPPED and self.resumable:
            self.resumable = False
            self.servo.reset()
            self.detector.reset()
            self._hold(self.counts, M.HOLDING, why)
            self.send_state()

    def collision_stop(self, reason: str) -> None:
        """STOP from the planner (its Peak Detector saw a collision, §7.4a): zero drive, then
        the recovery of a collision stop (`_recover_later`).  Stopped already for a collision
        the controller saw itself, it is the same one: nothing more to do."""
        if self.mode is M.STOPPED and self._back_off_at is not None:
            self.stats.stops += 1
            return
        self.stop(reason)
        if self.mode is M.STOPPED:
            self._recover_later()

    def planner_alive(self, alive: bool) -> None:
        """The planner's liveliness changed; lost mid-path: finish this move, then hold."""
        move = self._move
        if alive or not self._cfg.safety.watch_planner or move is None:
            return
        if move.purpose is not Purpose.PATH:
            return
        if self.mode is M.FOLLOWING:
            log.warning("planner lost mid-path: finishing move %d, then holding", move.number)
            self._plan.clear()
            self._go(M.FINISHING, "planner lost mid-path")
        elif self.mode is M.KEEPING_OUT:
            self._hold(self.counts, M.HOLDING, "planner lost while keeping out of the area")

    def park_for_shutdown(self) -> bool:
        """Shutdown: drive straight to park and stay there; False (hold) when that is unsafe.

        Unsafe: the arm is stopped, faulted or calibrating, or the straight joint-space move
        to park would cross the camera's area (where obstacles are) outside the waist range
        of the idle task (which is free of obstacles by design, §6.5).
        """
        if self.mode in (M.STOPPED, M.CALIBRATING, M.FAULT):
            return False
        park = deg_to_counts(PARK_DEG)
        if not self.trail.straight_is_safe(self.counts, park):
            self._hold(self.counts, M.HOLDING, "shutdown: the way to park crosses the camera area")
            return False
        self._plan.clear()
        move = Move(park, purpose=Purpose.PARK, speed=0.5, final=True)
        self._start_move(move, self.counts, M.SHUTTING_DOWN)
        return True

    def fault(self, reason: str) -> None:
        """A fault: zero drive, mode fault, for good (the app writes the DACs)."""
        log.error("fault: %s", reason)
        self._go(M.FAULT, reason)
        self._move = None
        self._plan.clear()
        self.guard.release()
        self.servo.reset()
        self.dacs = ZERO_DACS
        self.send_state()

    # ------------------------------------------------------------------ the cycle

    def cycle(
        self, counts: IntArray, dt_s: float, switches: Switches | None = None
    ) -> tuple[int, int, int]:
        """One servo cycle: the encoder counts in, the DAC bytes out.

        Args:
            counts: the continuous encoder counts (the supervisor adds the calibration
                offsets it found). Shape (3,).
            dt_s: time since the previous cycle.
            switches: the limit switches (needed while calibrating).

        Raises:
            CalibrationError: calibration failed (the mode is then fault, the DACs zero).
        """
        self._cycles += 1
        if self.mode is M.CALIBRATING:
            self.dacs = self._calibrate(counts, dt_s, switches)
        else:
            self.counts = counts + self._offsets
            self._rate = measured_rate_cpp(
                self.counts, self._last_counts, dt_s, self._cfg.servo.period_s
            )
            self._last_counts = self.counts
            why = None if self.mode is M.FAULT else self.plausibility.implausible(self.counts)
            if why is not None:
                self.stats.encoder_faults += 1
                self.fault(f"implausible encoder reading: {why}")
            if self.mode is M.STOPPED and self._back_off_at is not None:
                if self._now() >= self._back_off_at:
                    self._back_off()
            elif self.mode is M.BACKING_OFF and self._now() > self._back_off_until:
                self._stop(f"backing off took over {self._cfg.recovery.timeout_s:g} s")
            if self.mode in _ZERO_DRIVE:
                self.servo.reset()
                self.dacs = ZERO_DACS
            else:
                self.dacs = self._drive(self.counts, dt_s)
        if self._cycles % self.state_every == 0:
            self.send_state()
        return self.dacs

    def _calibrate(
        self, counts: IntArray, dt_s: float, switches: Switches | None
    ) -> tuple[int, int, int]:
        self.counts = counts.copy()
        if self._calibrator is None:  # not started yet
            return ZERO_DACS
        if switches is None:
            raise ValueError("calibrating needs the limit switches every cycle")
        try:
            dacs = self._calibrator.step(counts, switches, dt_s)
        except CalibrationError as err:
            self.fault(str(err))
            raise
        offsets = self._calibrator.offsets
        if offsets is not None:
            self._calibrator = None
            self._offsets = offsets
            self.counts = counts + offsets
            self.detector.reset()
            self.servo.reset()
            self._calibrated()
        return dacs

    def _drive(self, counts: IntArray, dt_s: float) -> tuple[int, int, int]:
        move = self._move
        assert move is not None, f"no move in mode {self.mode.value}"
        rate = self._rate
        now_in, ahead_in = self.area.predict(counts, rate)
        if self.mode is M.KEEPING_OUT and not now_in and ahead_in:
            self.stats.env_holds += 1
            self._hold(counts, M.HOLDING, "environment changed: next motion would enter the area")
        off = self.guard.off_course(self._now(), counts, dt_s <= 1.5 * self._cfg.servo.period_s)
        if off is not None and not self._harmless_stray(off, counts, rate):
            self._following_error(off)
        move = self._move
        assert move is not None
        holding = move.purpose is Purpose.HOLD
        # braking onto a hold point outside: only a real entry counts, not the prediction
        self.area.update(self._now(), counts, now_in if holding else ahead_in)
        if holding:
            stack, direction = self.strategic.optimum, np.ones(3)
        else:
            stack, direction = self._selection.stack, self._direction
        aim = move.target_counts
        if not holding and self.tracker is not None and self._coordinated:
            aim = self.tracker.targets(counts, rate)
            if self.tracker.rebased is not None:  # braked: the move sets out from here
                if move.purpose is Purpose.PATH:
                    self.guard.command(self.tracker.rebased, move.target_counts)
                self.tracker.rebased = None
        out = self.servo.step(counts, aim, direction, stack, dt_s, move.speed)
        # §7.4b: "a large error demand" is this cycle's (a joint coordination holds back has none)
        joint = self.detector.update(self._now(), counts, out.error_counts)
        if joint is not None:
            self._collision(joint, out.error_counts)
            return ZERO_DACS
        if not holding:
            self._check_arrival(move, move.target_counts - counts, rate)
        return out.dacs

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
            self.trail.passed(move.target_counts)
        elif move.purpose in (Purpose.RETRACE, Purpose.BACK_OFF):
            self.trail.returned_to(move.number)  # back at trail[number] (-1: at park)
        if move.purpose is Purpose.BACK_OFF and move.final:
            self._hold(move.target_counts, M.HOLDING, "backed off after the collision stop")
            self.send_state()
            return
        if self.mode is M.FINISHING:
            self._hold(move.target_counts, M.HOLDING, "planner lost: move finished, holding")
            return
        if self.mode is M.KEEPING_OUT and self.area.inside and move.purpose is not Purpose.PARK:
            self._hold(
                move.target_counts,
                M.HOLDING,
                "environment changed: move finished inside the area, holding",
            )
            return
        if move.purpose is Purpose.PATH and move.final:
            self._plan.extend(self.trail.retrace())
            if self._cfg.idle.enabled:
                self.path_id = 0
        self._begin_next(move.target_counts, f"move {move.number} ({move.purpose.value}) done")

    def _begin_next(self, start: IntArray, why: str) -> None:
        """Make the next planned move from `start` (the previous target, or where the arm
        is); with nothing planned, the idle task, else hold (parked, if at park)."""
        if not self._plan and self.mode is not M.SHUTTING_DOWN:
            if not (self.mode is M.KEEPING_OUT and self.area.inside):
                idle = self.trail.idle_move(self.counts)
                if idle is not None:
                    self._plan.append(idle)
                elif self._cfg.idle.enabled and self.mode is not M.HOLDING:
                    log.warning("no clear way into the idle task from %s: holding", self.q_deg)
        if not self._plan:
            tol = self._cfg.servo.via_tol_counts
            at_park = bool(np.all(np.abs(self.counts - deg_to_counts(PARK_DEG)) <= tol))
            self._hold(self.counts, M.PARKED if at_park else M.HOLDING, why)
            return
        move = self._plan.popleft()
        if self.mode is M.KEEPING_OUT:
            mode = M.KEEPING_OUT
        elif self.mode is M.SHUTTING_DOWN:
            mode = M.SHUTTING_DOWN
        else:
            mode = _MODE_OF[move.purpose]
        self._start_move(move, start, mode)

    def _start_move(self, move: Move, start: IntArray, mode: ArmMode) -> None:
        self._go(mode, f"{move.purpose.value} move {move.number} to {move.target_deg}")
        self._move = move
        self._strayed_this_move = False
        delta = move.target_counts - self.counts
        self._direction = np.where(delta >= 0, 1.0, -1.0)
        self._select_tables(move)
        # a §7.3 adapted move, or the one after it (the arm comes in running on, by design)
        after_adapted = self._move_adapted
        self._move_adapted = self._adapted(move)
        self._coordinated = self.tracker is not None and not (self._move_adapted or after_adapted)
        if self.tracker is not None and self._coordinated:
            tables = self._selection.stack.tables
            laws = (tables[0].params, tables[1].params, tables[2].params)
            self.tracker.begin(start, move.target_counts, laws, self.counts, self._rate)
        braking = self.tracker is not None and self.tracker.braking_to is not None
        if move.purpose is not Purpose.PATH or not self._coordinated or braking:
            # the controller's own moves (see FollowingGuard), a §7.3 adapted one, or the arm
            # is first brought to rest: the guard takes the move up where it sets out
            self.guard.release()
        else:
            self.guard.command(start, move.target_counts)
        self._emit(NewDemand(move.path_id, move.number, move.flags, move.target_deg, self._now()))

    def _adapted(self, move: Move) -> bool:
        """A locus move whose tables the §7.3 adaption changed (a CHANGE_LUT flag or a
        LUT-CHANGE): its irrelevant stops run on past the point and its irregular stops turn
        back short of it by design, so it — and the move after it, which the arm enters
        running — is neither coordinated nor held to its segment."""
        if move.purpose is not Purpose.PATH:
            return False
        changes = self.strategic.changes
        return bool(move.flags & MoveFlags.CHANGE_LUT) or any(
            (move.number, joint) in changes for joint in range(3)
        )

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

    def _hold(self, counts: IntArray, mode: ArmMode, why: str) -> None:
        """Servo on `counts` from now on (`mode` HOLDING or PARKED)."""
        log.info("holding at %s: %s", as_q(counts_to_deg(counts)), why)
        self._go(mode, why)
        self._move = hold_at(counts, self.path_id)
        self._move_adapted = False
        self._plan.clear()
        self.guard.release()

    def _stop(self, why: str) -> None:
        log.warning("arm stopped: %s", why)
        self._go(M.STOPPED, why)
        self._back_off_at = None
        self.resumable = False
        self._move = None
        self._move_adapted = False
        self._plan.clear()
        self.guard.release()
        self.servo.reset()
        self.detector.reset()
        self.dacs = ZERO_DACS
        self.send_state()

    def _harmless_stray(self, off: OffCourse, counts: IntArray, rate_cpp: FloatArray) -> bool:
        """Off course by no more than `safety.stray_cap_mm`, still moving (faster than the
        §7.4b rule's low speed), with the arm now and `STRAY_LOOKAHEAD_CYCLES` ahead in space
        known to be free (`LocusCheck.free`): the skin the guard keeps is there for the
        obstacles, and none is near (measured: the remote servo strays 15 mm on time under
        load, in the open).  A jammed joint stalls the coordinated move, so it is held."""
        safety = self._cfg.safety
        speed_deg_s = float(np.abs(counts_to_deg(rate_cpp)).max()) / self._cfg.servo.period_s
        if off.moved_mm > safety.stray_cap_mm or speed_deg_s <= safety.low_speed_deg_s:
            return False
        ahead = counts + STRAY_LOOKAHEAD_CYCLES * rate_cpp
        if not self.world.free(counts_to_deg(np.stack([counts, ahead]))):
            return False
        self.stats.strays += 1
        if not self._strayed_this_move:  # the guard asks again every persist_s
            log.info("off course in free space, not held: %s", off.reason)
        self._strayed_this_move = True
        return True

    def _following_error(self, off: OffCourse) -> None:
        """Off the commanded segment: a COLLISION report (the planner ends the task) and hold.

        Hold, not zero drive: at zero drive the balance spring lifts the shoulder and gravity
        drops the forearm, moving the arm further off.  Holding where it is leaves a jammed
        joint without force; a joint being pushed resists, and the growing error with no
        speed is then the §7.4b collision, which does zero the drive.
        """
        self.stats.following_errors += 1
        reason = f"following error: {off.reason}"
        log.warning("arm held: %s", reason)
        self._emit(Collision("controller", off.joint, self.q_deg, self._now(), reason))
        self.detector.reset()
        self._hold(self.counts, M.HOLDING, reason)
        self.send_state()

    def _collision(self, joint: int, error: IntArray) -> None:
        self.stats.collisions += 1
        speed = float(self.detector.last_speed_deg_s[joint])
        n = self._cfg.safety.readings
        reason = f"joint {joint}: {speed:.2f} deg/s, error {int(error[joint])} counts, {n} readings"
        self._emit(Collision("controller", joint, self.q_deg, self._now(), reason))
        self._stop(f"collision, {reason}")
        self._recover_later()

    def _recover_later(self) -> None:
        """After a collision stop (§9.6): zero drive for `recovery.pause_s`, then back off
        along the path just followed (`_back_off`) — unless recovery is off or this task
        has had its `recovery.max_per_task` collisions (then stopped until a new locus)."""
        rec = self._cfg.recovery
        self._collisions_this_task += 1
        if not rec.enabled or self._collisions_this_task > rec.max_per_task:
            log.warning(
                "collision %d of task %s: not backing off; stopped until a new locus",
                self._collisions_this_task,
                self._task_id,
            )
            return
        self._back_off_at = self._now() + rec.pause_s

    def _back_off(self) -> None:
        """Back along the trail with the look-up table selection restored (the §7.3 changes
        forgotten: they may be what made the arm meet the obstacle); holding at its end."""
        self._back_off_at = None
        rec = self._cfg.recovery
        move = self.trail.back_off(self.counts, rec.back_off_deg, rec.speed)
        if move is None:
            log.warning("collision stop with no path to back off along: stopped until a new locus")
            return
        self.stats.recoveries += 1
        self.strategic.clear_changes()
        self.servo.reset()
        self.detector.reset()
        self._back_off_until = self._now() + rec.timeout_s
        self._start_move(move, self.counts, M.BACKING_OFF)
        self.send_state()

    def send_state(self) -> None:
        """Emit one STATE (telemetry, and at once on accepting a locus)."""
        target = self._move.target_deg if self._move is not None else self.q_deg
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
