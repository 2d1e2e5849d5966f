"""ROBOT-ENTERING / ROBOT-LEAVING (§3.4c): told to vision before the arm reaches the camera's area.

Every cycle the controller predicts where the arm would stop (per joint v²/2a ×
`STOP_FACTOR` plus the via tolerance, along the direction of motion) and samples the
camera's area from here to there.

* **Entering** is announced as soon as that prediction touches the area, so before the arm
  does, and is never held back: vision must not take the arm for an obstacle.
* **Leaving** needs the arm *clearly* out: neither the arm, nor its prediction, nor any
  configuration within `exit_margin_deg` of it (per joint) touches the area (hysteresis),
  continuously for `dwell_s` (a dwell).

Why these two numbers keep the events at least `min_interval_s` apart: a leaving follows
its entering by at least the dwell (the out-condition can only start once the prediction
has left the area), and the dwell is at least `min_interval_s`.  An entering follows a
leaving only once the arm's prediction touches the area again, and at the leaving nothing
within `exit_margin_deg` did; the margin is each joint's top speed times `min_interval_s`
plus its longest prediction (≈ 22° for the base), so the arm cannot get its prediction
into the area sooner.
Before this, ROBOT-ENTERING / ROBOT-LEAVING flapped (7 alternating events in 103 ms while
θ1 rose steadily at the area's edge: the prediction's length follows the measured speed,
whose count quantisation made it touch and miss in turn) and vision, between such a pair,
took the arm for an obstacle.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.robot import counts_to_deg
from protocol.messages import Message, RobotEntering, RobotLeaving, as_q
from services.controller.moves import IntArray

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
WorkArea = Callable[[FloatArray], BoolArray]

STOP_FACTOR = 1.5
"""Safety factor on the predicted braking distance."""
LOOKAHEAD_SAMPLES = 6
"""Samples of the work area from the arm to its predicted stop."""
_BOX_LEVELS = np.linspace(-1.0, 1.0, 5)
_BOX = np.array(list(itertools.product(_BOX_LEVELS, repeat=3)), dtype=np.float64)
"""The exit test's samples of the ±margin box around the arm, as fractions of the margin."""


@dataclass(slots=True)
class AreaStats:
    """Counters for the report and the tests."""

    entering: int = 0
    leaving: int = 0
    quick_reentries: int = 0
    """Enterings sent within `min_interval_s` of a leaving (never held back; should stay 0)."""


class AreaWatch:
    """Decides ROBOT-ENTERING / ROBOT-LEAVING from the arm's state, cycle by cycle.

    Args:
        work_area: configurations (n, 3) deg → whether the arm is over the camera's field (n,).
        emit: hands a message to the bus; must not block.
        decel_cpp2: per joint, the deceleration the servo assumes (counts per period²).
        full_speed_cpp: per joint, the speed at full drive (counts per period).
        via_tol_counts: added to the predicted stop along the direction of motion.
        period_s: the servo period.
        min_interval_s: the least time between two events.
    """

    def __init__(
        self,
        work_area: WorkArea,
        emit: Callable[[Message], None],
        decel_cpp2: FloatArray,
        full_speed_cpp: FloatArray,
        via_tol_counts: int,
        period_s: float,
        min_interval_s: float,
    ) -> None:
        self._work_area = work_area
        self._emit = emit
        self._decel_cpp2 = np.asarray(decel_cpp2, dtype=np.float64)
        self._via_tol = via_tol_counts
        self.dwell_s = min_interval_s
        top = np.asarray(full_speed_cpp, dtype=np.float64)
        longest_stop_deg = counts_to_deg(self._stop_counts(top))
        top_deg_s = counts_to_deg(top) / period_s
        self.exit_margin_deg: FloatArray = top_deg_s * min_interval_s + longest_stop_deg
        self._min_interval_s = min_interval_s
        self.inside = False
        self._out_since_s: float | None = None
        self._last_leaving_s: float | None = None
        self.stats = AreaStats()

    def _stop_counts(self, rate_cpp: FloatArray) -> FloatArray:
        """Predicted stopping distance per joint, signed along the motion (counts)."""
        braking = rate_cpp * np.abs(rate_cpp) / (2.0 * self._decel_cpp2) * STOP_FACTOR
        stop: FloatArray = braking + np.sign(rate_cpp) * self._via_tol
        return stop

    def reset(self, counts: IntArray) -> None:
        """Start from the arm at `counts` (after calibration): inside or not, no event."""
        q = counts_to_deg(counts)
        self.inside = bool(self._work_area(q[np.newaxis, :])[0])
        self._out_since_s = None

    def predict(self, counts: IntArray, rate_cpp: FloatArray) -> tuple[bool, bool]:
        """(The arm is in the area now, its predicted stop touches the area.)

        Args:
            counts: calibrated counts. Shape (3,).
            rate_cpp: the measured change of position per period. Shape (3,).
        """
        q = counts_to_deg(counts)
        f = np.linspace(0.0, 1.0, LOOKAHEAD_SAMPLES)[:, np.newaxis]
        touched = self._work_area(q + f * counts_to_deg(self._stop_counts(rate_cpp)))
        return bool(touched[0]), bool(np.any(touched))

    def update(self, t_s: float, counts: IntArray, entering: bool) -> None:
        """One cycle: announce entering or leaving if due.

        Args:
            t_s: controller time.
            counts: calibrated counts. Shape (3,).
            entering: the arm's predicted stop touches the area (`predict`); for an arm
                braking onto a hold point outside, only a real entry (the arm itself).
        """
        q = counts_to_deg(counts)
        if entering:
            self._out_since_s = None
            if not self.inside:
                self._enter(t_s, q)
        elif self.inside:
            clear = not np.any(self._work_area(q + _BOX * self.exit_margin_deg))
            if not clear:
                self._out_since_s = None
            elif self._out_since_s is None:
                self._out_since_s = t_s
            elif t_s - self._out_since_s >= self.dwell_s - 1e-9:
                self._leave(t_s, q)

    def _enter(self, t_s: float, q: FloatArray) -> None:
        if self._last_leaving_s is not None and t_s - self._last_leaving_s < self._min_interval_s:
            self.stats.quick_reentries += 1
        self.inside = True
        self.stats.entering += 1
        self._emit(RobotEntering(q_deg=as_q(q)))

    def _leave(self, t_s: float, q: FloatArray) -> None:
        self.inside = False
        self._out_since_s = None
        self._last_leaving_s = t_s
        self.stats.leaving += 1
        self._emit(RobotLeaving(q_deg=as_q(q)))
