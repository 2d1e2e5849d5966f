"""The controller's own collision stop (§7.4b).

"After each position reading was taken, the timer was interrogated and providing the
timer had not changed in excess of a preset limit, the velocity was calculated. If
three consecutive velocity readings were low and a large error demand existed, a
collision was assumed and the manipulator was stopped."

Readings are taken every `reading_period_s` of controller time (not every servo
cycle, so "low velocity" is measured over a span long enough to mean something); a
reading whose interval exceeds twice that period is discarded, like the original's
`TimeLimit%`, and does not count either way.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import numpy.typing as npt

from cell.robot import COUNTS_PER_DEG, FOREARM_MM, JOINT_NAMES, LOWER_DEG, REACH_MM, UPPER_DEG
from services.controller.config import SafetyConfig

log = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]


class CollisionDetector:
    """Counts consecutive low-velocity, large-error readings per joint.

    Args:
        cfg: the rule's limits.
        counts_per_deg: per joint, to turn counts per second into degrees per second.
    """

    def __init__(self, cfg: SafetyConfig, counts_per_deg: tuple[int, int, int]) -> None:
        self._cfg = cfg
        self._cpd = np.asarray(counts_per_deg, dtype=np.float64)
        self._t_s: float | None = None
        self._counts = np.zeros(3, dtype=np.int64)
        self._strikes = np.zeros(3, dtype=np.int64)
        self.last_speed_deg_s = np.zeros(3)

    def reset(self) -> None:
        """Start afresh (a new move sequence, or after a stop)."""
        self._t_s = None
        self._strikes[:] = 0

    def update(self, t_s: float, counts: IntArray, error_counts: IntArray) -> int | None:
        """Feed one servo cycle; return the joint that collided, or None.

        Args:
            t_s: controller time of the reading.
            counts: calibrated encoder counts. Shape (3,).
            error_counts: target − position. Shape (3,).
        """
        if self._t_s is None:
            self._t_s, self._counts = t_s, counts.copy()
            return None
        dt = t_s - self._t_s
        if dt < self._cfg.reading_period_s - 1e-9:
            return None
        moved = counts - self._counts
        self._t_s, self._counts = t_s, counts.copy()
        if dt > 2.0 * self._cfg.reading_period_s:
            log.debug("collision rule: reading interval %.3f s too long, discarded", dt)
            return None
        self.last_speed_deg_s = np.abs(moved) / self._cpd / dt
        suspect = (self.last_speed_deg_s < self._cfg.low_speed_deg_s) & (
            np.abs(error_counts) > self._cfg.large_error_counts
        )
        self._strikes = np.where(suspect, self._strikes + 1, 0)
        hit = np.flatnonzero(self._strikes >= self._cfg.readings)
        if hit.size:
            return int(hit[0])
        return None


def per_joint_skin_deg(margin_mm: float) -> float:
    """How far (degrees, in every joint at once) the arm may be off a checked configuration
    before its surface can leave the robot model's `margin_mm` safety skin.

    A joint turning by δ moves a point at distance r from its axis by at most r·δ (the
    chord is shorter than the arc), so turning all three by at most δ each moves any point of
    the links by at most (R1 + R2 + R3)·δ, with R the largest distance of a link point from
    each axis: the base and shoulder axes meet at the origin, so R1 = R2 = L1 + L2 = 380 mm
    (the fore-tip, stretched out); the elbow moves the forearm only, R3 = L2 = 160 mm.  The
    capsule axes are straight between the origin, the elbow and the fore-tip, so their points
    move no more than their ends.  Hence δ = margin / 920 mm per radian: 0.62° for 10 mm.
    """
    lever_mm = 2.0 * REACH_MM + FOREARM_MM
    return math.degrees(margin_mm / lever_mm)


class EncoderPlausibility:
    """Encoder readings outside the joint limits plus a margin are a fault, not a position.

    Args:
        margin_deg: how far past a joint limit a reading may be (overshoot, the mechanical
            end stops sit 2° beyond the limits) before it is taken for nonsense (a wrong
            encoder zero, a counter fault).
    """

    def __init__(self, margin_deg: float) -> None:
        self._lo = np.asarray(LOWER_DEG) - margin_deg
        self._hi = np.asarray(UPPER_DEG) + margin_deg
        self.faults = 0

    def implausible(self, counts: IntArray) -> str | None:
        """Why the reading cannot be the arm's configuration, or None."""
        q = counts / np.asarray(COUNTS_PER_DEG, dtype=np.float64)
        bad = np.flatnonzero((q < self._lo) | (q > self._hi))
        if not bad.size:
            return None
        self.faults += 1
        return ", ".join(
            f"{JOINT_NAMES[j]} reads {q[j]:.1f}° (plausible {self._lo[j]:.0f}..{self._hi[j]:.0f}°)"
            for j in bad
        )


class FollowingGuard:
    """Stops the arm when a joint leaves the corridor of its commanded move.

    The joint servo drives each joint on its own (fig 3.17), from where the previous move
    ended (its target) towards the current target, so a joint that keeps to its command lies
    between the two — give or take the via tolerance, within which a move counts as passed,
    and a pass-through joint's creep on towards the next target.  A joint outside that
    corridor by more than `per_joint_skin_deg` (of the part of the skin the guard may use) is
    being pushed, has lost its drive, or is running away; the arm is stopped while it is still
    inside the safety skin around the configurations the move commanded.

    Args:
        allowance_deg: the allowed excursion per joint, degrees.
        via_tol_counts: a move counts as passed this far short of its target.
    """

    def __init__(self, allowance_deg: float, via_tol_counts: int) -> None:
        self.allowance_counts = allowance_deg * np.asarray(COUNTS_PER_DEG, dtype=np.float64)
        self._slack = self.allowance_counts + via_tol_counts
        self._lo: npt.NDArray[np.float64] | None = None
        self._hi: npt.NDArray[np.float64] | None = None
        self.trips = 0

    def command(self, start: IntArray, target: IntArray, beyond: IntArray | None = None) -> None:
        """A new move from `start` (the previous target) to `target`; `beyond`: the next
        target, for joints that pass through this one towards it."""
        ends = [start, target] if beyond is None else [start, target, beyond]
        pts = np.asarray(ends, dtype=np.float64)
        self._lo = pts.min(axis=0) - self._slack
        self._hi = pts.max(axis=0) + self._slack

    def release(self) -> None:
        """No move commanded (holding, stopped): nothing to guard."""
        self._lo = self._hi = None

    def off_course(self, counts: IntArray) -> str | None:
        """Why the arm has left its corridor, or None."""
        if self._lo is None or self._hi is None:
            return None
        below, above = self._lo - counts, counts - self._hi
        out = np.maximum(below, above)
        bad = np.flatnonzero(out > 0)
        if not bad.size:
            return None
        self.trips += 1
        cpd = np.asarray(COUNTS_PER_DEG, dtype=np.float64)
        return ", ".join(
            f"{JOINT_NAMES[j]} {out[j] / cpd[j]:.2f}° outside its commanded move" for j in bad
        )
