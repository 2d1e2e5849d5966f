"""The way back to the idle task (§6.5): the arm's trail, its retrace, and the waist swing.

After a path the arm goes back to the §6.5 simulated task along its *trail*: every
configuration it passed since it left the idle task, through every locus it followed (a
task's repetitions and re-plans), each clear when it was planned.  The way back cuts the
trail's loops (a configuration passed twice is left from its first visit) and ends at the
first trail point `IDLE_ENTRY_MARGIN_DEG` inside the idle waist range; a trail that set out
from the straight move to park ends by finishing that move.  The straight move into the
swing is made only if it keeps out of the camera's area outside the waist range (the idle
region is free of obstacles by design); otherwise there is no idle move and the arm holds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from cell.robot import PARK_DEG, counts_to_deg, deg_to_counts
from services.controller.config import IdleConfig
from services.controller.moves import IntArray, Move, Purpose

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
WorkArea = Callable[[FloatArray], BoolArray]

IDLE_ENTRY_MARGIN_DEG = 2.0
"""A retrace ends at the first trail point this far inside the idle waist range (the arm
passes a retrace point within the via tolerance, so it is still inside when it gets there)."""
_STRAIGHT_SAMPLES = 33


class Trail:
    """The configurations the arm passed since it left the idle task, and the way back.

    Args:
        idle: the idle task's settings.
        via_tol_counts: a via point is passed within this many counts (loops are cut with it).
        work_area: configurations (n, 3) deg → whether the arm is over the camera's field (n,).
    """

    def __init__(self, idle: IdleConfig, via_tol_counts: int, work_area: WorkArea) -> None:
        self._idle = idle
        self._tol = via_tol_counts
        self._work_area = work_area
        # configurations (counts) in order; reversed, the way back (empty in the idle task)
        self._points: list[IntArray] = []
        self._from_park = False
        self._idle_side = 1
        self._idle_number = 0

    def __len__(self) -> int:
        return len(self._points)

    def set_out(self, counts: IntArray, on_way_to_park: bool) -> None:
        """A locus was accepted with the arm at `counts`: where it sets out from (or leaves
        the superseded locus or its way back)."""
        if not self._points:
            self._from_park = on_way_to_park
        self._points.append(counts.copy())

    def passed(self, target_counts: IntArray) -> None:
        """A locus move's destination was passed."""
        self._points.append(target_counts.copy())

    def returned_to(self, number: int) -> None:
        """A retrace move ended: the arm is back at trail point `number` (-1: at park)."""
        del self._points[number + 1 :]

    def in_idle_range(self, counts: IntArray) -> bool:
        """Inside the idle task's waist range by `IDLE_ENTRY_MARGIN_DEG`."""
        waist, margin = self._idle.waist_deg, IDLE_ENTRY_MARGIN_DEG
        return bool(waist[0] + margin <= counts_to_deg(counts)[0] <= waist[1] - margin)

    def straight_is_safe(self, start: IntArray, target: IntArray) -> bool:
        """Whether the straight joint-space move `start` → `target` keeps out of the camera's
        area (where obstacles are) outside the idle task's waist range (free by design, §6.5)."""
        f = np.linspace(0.0, 1.0, _STRAIGHT_SAMPLES)[:, np.newaxis]
        q = counts_to_deg(start + f * (target - start))
        waist = self._idle.waist_deg
        risky = self._work_area(q) & ((q[:, 0] < waist[0]) | (q[:, 0] > waist[1]))
        return not bool(np.any(risky))

    def retrace(self) -> list[Move]:
        """After the goal: the moves back along the trail (clear when planned) to the idle range.

        A retrace move's number is the trail index it returns to, so a locus that comes
        during the retrace continues the trail from where the arm got back to.  Without the
        idle task no way back is needed: the trail is dropped and the arm holds at the goal.
        """
        if not self._idle.enabled:
            self._points = []
            return []
        trail = np.array(self._points, dtype=np.int64).reshape(-1, 3)
        moves: list[Move] = []
        j = len(trail) - 1  # the goal: the arm is there
        while j > 0:
            same = np.flatnonzero(np.all(np.abs(trail[:j] - trail[j]) <= self._tol, axis=1))
            if same.size:
                j = int(same[0])  # the same configuration, visited earlier: no move
            if j == 0 or self.in_idle_range(trail[j]):
                break
            j -= 1
            moves.append(Move(trail[j], purpose=Purpose.RETRACE, number=j))
        if j == 0 and self._from_park and not self.in_idle_range(trail[0]):
            # back where the locus found it on its straight way to park: finish that move
            park = deg_to_counts(PARK_DEG)
            moves.append(Move(park, purpose=Purpose.RETRACE, number=-1, speed=0.5))
        return moves

    def back_off(self, counts: IntArray, min_deg: float, speed: float) -> Move | None:
        """After a collision stop at `counts` (§9.6): the move back along the trail — the path
        just followed, clear when planned — to its last point at least `min_deg` (largest
        joint difference) from the arm, or to where the trail began.  The trail points nearer
        than that are skipped: a via point counts as passed within the via tolerance, so the
        last one may lie beyond the arm, in the obstacle's direction.  None: no trail (the arm
        was in the idle task, parking or retracing, which run where the cell is free by
        design), so there is nothing to back off along.

        Its number is the trail index it returns to (as for the retrace).
        """
        for j in range(len(self._points) - 1, -1, -1):
            far = np.abs(counts_to_deg(self._points[j] - counts)).max() >= min_deg
            if far or j == 0:
                return Move(
                    self._points[j], purpose=Purpose.BACK_OFF, number=j, speed=speed, final=True
                )
        return None

    def idle_move(self, counts: IntArray) -> Move | None:
        """The next swing of the waist from `counts`, or None when there is no clear way."""
        idle = self._idle
        if not idle.enabled:
            return None
        waist = idle.waist_deg[1] if self._idle_side < 0 else idle.waist_deg[0]
        target = deg_to_counts((waist, *idle.pose_deg))
        if not self.straight_is_safe(counts, target):
            return None
        self._idle_side = -self._idle_side
        self._idle_number += 1
        self._points = []
        return Move(target, purpose=Purpose.IDLE, number=self._idle_number)
