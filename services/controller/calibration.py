"""Limit-switch calibration (§3.6): each joint's switch in the safe order sets its encoder zero.

"The joints were calibrated before use by driving each of the joints slowly to a set
of limit switches ... Once the limit switch for the shoulder joint was detected the
Elbow was raised and finally the base was driven clockwise to the end stop."

The counters power up at an arbitrary value, so until calibration only relative
motion is known.  Each joint in `cfg.order` is servoed along a target that moves
at `speed_deg_s` towards its switch (a moving target rather than a fixed drive, so
gravity and the load-dependent friction cannot stall it); when the switch makes,
the joint backs off `backoff_deg` and comes back at `slow_speed_deg_s`, so the
switch's edge is caught to within a count or two.  A switch already made at the
start is first backed off.  The other joints hold still throughout.  Parking
afterwards is the supervisor's first move.

Calibration is a mode of the one servo loop (`ArmMode.CALIBRATING`), not a loop of its own:
the procedure is written as a generator that yields once per servo cycle, and
`Calibrator.step` advances it by one reading, returning that cycle's DACs.
"""

from __future__ import annotations

import logging
from collections.abc import Generator

import numpy as np
import numpy.typing as npt

from cell.robot import COUNTS_PER_DEG, JOINT_NAMES, deg_to_counts
from protocol.errors import WorkcellError
from services.controller.config import CalibrationConfig
from services.controller.luts import TableStack
from services.controller.safety import CollisionDetector
from services.controller.servo import JointServo

log = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]
Switches = tuple[bool, bool, bool]

_RELEASE_DEG = 10.0
_BACKOFF_TOL_COUNTS = 4
_BACKOFF_WAIT_S = 3.0

_Procedure = Generator[tuple[int, int, int], tuple[IntArray, Switches, float], None]
"""Yields one cycle's DACs; is sent the next reading (continuous counts, switches, dt_s)."""


class CalibrationError(WorkcellError):
    """A limit switch was not found (or did not release) within the allowed travel."""

    def __init__(self, joint: int, what: str) -> None:
        self.joint = joint
        super().__init__(f"calibration of the {JOINT_NAMES[joint]}: {what}")


class Calibrator:
    """The §3.6 procedure, one servo cycle per `step`.

    Args:
        cfg: the calibration settings.
        servo: the joint servo (its integrator helps the slow tracking).
        stack: the tables to servo with (the optimum ones).
        first: the reading before calibration starts: (continuous counts, switches).
        period_s: the nominal cycle period.
        detector: the §7.4b collision rule: a joint that stalls short of its switch (a
            jam, or an end stop with a failed switch) ends the calibration at once.
    """

    def __init__(
        self,
        cfg: CalibrationConfig,
        servo: JointServo,
        stack: TableStack,
        first: tuple[IntArray, Switches],
        period_s: float,
        detector: CollisionDetector,
    ) -> None:
        self._cfg = cfg
        self._servo = servo
        self._stack = stack
        self.counts, self.switches = first[0].copy(), first[1]
        self._target = self.counts.astype(np.float64)
        self._dt_s = period_s
        self._detector = detector
        self._t_s = 0.0
        self._error = np.zeros(3, dtype=np.int64)
        self.offsets: IntArray | None = None
        """The counts to add to the continuous counts, once every joint is calibrated."""
        self._procedure = self._run()
        self._dacs = next(self._procedure)

    def step(self, counts: IntArray, switches: Switches, dt_s: float) -> tuple[int, int, int]:
        """One servo cycle: the reading in, this cycle's DACs out (zero drive once done).

        Raises:
            CalibrationError: a switch was not found, did not release, or a joint stalled.
        """
        if self.offsets is not None:
            return self._dacs
        self.counts, self.switches, self._dt_s = counts.copy(), switches, dt_s
        self._t_s += dt_s
        joint = self._detector.update(self._t_s, self.counts, self._error)
        if joint is not None:
            raise CalibrationError(
                joint, "stalled before its limit switch made (jammed, or at an end stop)"
            )
        try:
            self._dacs = self._procedure.send((self.counts, switches, dt_s))
        except StopIteration:
            self._dacs = (0x80, 0x80, 0x80)
        return self._dacs

    def _run(self) -> _Procedure:
        offsets = np.zeros(3, dtype=np.int64)
        for joint in self._cfg.order:
            offsets[joint] = yield from self._joint(joint)
        log.info("calibrated: offsets %s counts", offsets.tolist())
        self.offsets = offsets

    def _joint(self, joint: int) -> Generator[tuple[int, int, int], object, int]:
        cfg = self._cfg
        sign = cfg.direction[joint]
        if self.switches[joint]:
            yield from self._seek(
                joint, -sign, cfg.speed_deg_s, until_made=False, travel_deg=_RELEASE_DEG
            )
        yield from self._seek(
            joint, sign, cfg.speed_deg_s, until_made=True, travel_deg=cfg.travel_deg
        )
        yield from self._seek(
            joint, -sign, cfg.speed_deg_s, until_made=False, travel_deg=_RELEASE_DEG
        )
        yield from self._travel(joint, -sign, cfg.speed_deg_s, cfg.backoff_deg)
        yield from self._seek(
            joint,
            sign,
            cfg.slow_speed_deg_s,
            until_made=True,
            travel_deg=cfg.backoff_deg + _RELEASE_DEG,
        )
        offset = int(deg_to_counts(cfg.switch_deg)[joint]) - int(self.counts[joint])
        log.info("%s switch at relative count %d", JOINT_NAMES[joint], self.counts[joint])
        return offset

    def _drive(self) -> Generator[tuple[int, int, int], object, None]:
        """Servo to the current target for one cycle."""
        out = self._servo.step(
            self.counts, np.rint(self._target).astype(np.int64), np.ones(3), self._stack, self._dt_s
        )
        self._error = out.error_counts
        yield out.dacs

    def _seek(
        self, joint: int, sign: int, speed_deg_s: float, *, until_made: bool, travel_deg: float
    ) -> Generator[tuple[int, int, int], object, None]:
        """Move the joint's target at `speed_deg_s` until its switch is (un)made; hold there."""
        travelled = 0.0
        while self.switches[joint] != until_made:
            step = speed_deg_s * self._dt_s
            travelled += step
            if travelled > travel_deg:
                state = "make" if until_made else "release"
                raise CalibrationError(joint, f"switch did not {state} within {travel_deg:g}°")
            self._target[joint] += sign * step * COUNTS_PER_DEG[joint]
            yield from self._drive()
        self._target[joint] = float(self.counts[joint])

    def _travel(
        self, joint: int, sign: int, speed_deg_s: float, distance_deg: float
    ) -> Generator[tuple[int, int, int], object, None]:
        """Move the joint's target `distance_deg` and wait until the joint is there."""
        goal = self._target[joint] + sign * distance_deg * COUNTS_PER_DEG[joint]
        while sign * (goal - self._target[joint]) > 0:
            step = speed_deg_s * self._dt_s * COUNTS_PER_DEG[joint]
            self._target[joint] += sign * min(step, abs(goal - self._target[joint]))
            yield from self._drive()
        waited_s = 0.0
        while abs(self.counts[joint] - goal) > _BACKOFF_TOL_COUNTS:
            if waited_s > _BACKOFF_WAIT_S:
                raise CalibrationError(
                    joint, f"did not back off {distance_deg:g}° within {_BACKOFF_WAIT_S:g} s"
                )
            yield from self._drive()
            waited_s += self._dt_s
