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
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable

import numpy as np
import numpy.typing as npt

from cell.robot import COUNTS_PER_DEG, JOINT_NAMES
from protocol.errors import WorkcellError
from services.controller.config import CalibrationConfig
from services.controller.luts import TableStack
from services.controller.safety import CollisionDetector
from services.controller.servo import JointServo

log = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]
Switches = tuple[bool, bool, bool]
Cycle = Callable[[tuple[int, int, int]], Awaitable[tuple[IntArray, Switches, float]]]
"""Write the DACs, wait for the next cycle, return (continuous counts, limit switches, dt_s)."""

CPD = np.asarray(COUNTS_PER_DEG, dtype=np.float64)
_RELEASE_DEG = 10.0
_BACKOFF_TOL_COUNTS = 4
_BACKOFF_WAIT_S = 3.0


class CalibrationError(WorkcellError):
    """A limit switch was not found (or did not release) within the allowed travel."""

    def __init__(self, joint: int, what: str) -> None:
        self.joint = joint
        super().__init__(f"calibration of the {JOINT_NAMES[joint]}: {what}")


class Calibrator:
    """Runs the §3.6 procedure through one `Cycle` callable.

    Args:
        cfg: the calibration settings.
        servo: the joint servo (its integrator helps the slow tracking).
        stack: the tables to servo with (the optimum ones).
        cycle: one bus cycle.
        first: the state read before calibration starts: (counts, switches).
        period_s: the nominal cycle period.
        detector: the §7.4b collision rule: a joint that stalls short of its switch (a
            jam, or an end stop with a failed switch) ends the calibration at once.
    """

    def __init__(
        self,
        cfg: CalibrationConfig,
        servo: JointServo,
        stack: TableStack,
        cycle: Cycle,
        first: tuple[IntArray, Switches],
        period_s: float,
        detector: CollisionDetector,
    ) -> None:
        self._cfg = cfg
        self._servo = servo
        self._stack = stack
        self._cycle = cycle
        self.counts, self.switches = first[0].copy(), first[1]
        self._target = self.counts.astype(np.float64)
        self._dt_s = period_s
        self._detector = detector
        self._t_s = 0.0
        self.dacs: tuple[int, int, int] = (0x80, 0x80, 0x80)

    async def run(self) -> IntArray:
        """Calibrate every joint; returns the offsets to add to the relative counts."""
        offsets = np.zeros(3, dtype=np.int64)
        for joint in self._cfg.order:
            offsets[joint] = await self._joint(joint)
        log.info("calibrated: offsets %s counts", offsets.tolist())
        return offsets

    async def _joint(self, joint: int) -> int:
        cfg = self._cfg
        sign = cfg.direction[joint]
        if self.switches[joint]:
            await self._seek(
                joint, -sign, cfg.speed_deg_s, until_made=False, travel_deg=_RELEASE_DEG
            )
        await self._seek(joint, sign, cfg.speed_deg_s, until_made=True, travel_deg=cfg.travel_deg)
        await self._seek(joint, -sign, cfg.speed_deg_s, until_made=False, travel_deg=_RELEASE_DEG)
        await self._travel(joint, -sign, cfg.speed_deg_s, cfg.backoff_deg)
        await self._seek(
            joint,
            sign,
            cfg.slow_speed_deg_s,
            until_made=True,
            travel_deg=cfg.backoff_deg + _RELEASE_DEG,
        )
        offset = int(round(cfg.switch_deg[joint] * CPD[joint])) - int(self.counts[joint])
        log.info("%s switch at relative count %d", JOINT_NAMES[joint], self.counts[joint])
        return offset

    async def _step(self) -> None:
        out = self._servo.step(
            self.counts, np.rint(self._target).astype(np.int64), np.ones(3), self._stack, self._dt_s
        )
        self.dacs = out.dacs
        self.counts, self.switches, self._dt_s = await self._cycle(out.dacs)
        self._t_s += self._dt_s
        joint = self._detector.update(self._t_s, self.counts, out.error_counts)
        if joint is not None:
            raise CalibrationError(
                joint, "stalled before its limit switch made (jammed, or at an end stop)"
            )

    async def _seek(
        self, joint: int, sign: int, speed_deg_s: float, *, until_made: bool, travel_deg: float
    ) -> None:
        """Move the joint's target at `speed_deg_s` until its switch is (un)made; hold there."""
        travelled = 0.0
        while self.switches[joint] != until_made:
            step = speed_deg_s * (self._dt_s)
            travelled += step
            if travelled > travel_deg:
                state = "make" if until_made else "release"
                raise CalibrationError(joint, f"switch did not {state} within {travel_deg:g}°")
            self._target[joint] += sign * step * CPD[joint]
            await self._step()
        self._target[joint] = float(self.counts[joint])

    async def _travel(self, joint: int, sign: int, speed_deg_s: float, distance_deg: float) -> None:
        """Move the joint's target `distance_deg` and wait until the joint is there."""
        goal = self._target[joint] + sign * distance_deg * CPD[joint]
        while sign * (goal - self._target[joint]) > 0:
            step = speed_deg_s * self._dt_s * CPD[joint]
            self._target[joint] += sign * min(step, abs(goal - self._target[joint]))
            await self._step()
        waited_s = 0.0
        while abs(self.counts[joint] - goal) > _BACKOFF_TOL_COUNTS:
            if waited_s > _BACKOFF_WAIT_S:
                raise CalibrationError(
                    joint, f"did not back off {distance_deg:g}° within {_BACKOFF_WAIT_S:g} s"
                )
            await self._step()
            waited_s += self._dt_s
