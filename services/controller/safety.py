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
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.robot import (
    FOREARM_MM,
    JOINT_NAMES,
    LOWER_DEG,
    REACH_MM,
    UPPER_ARM_MM,
    UPPER_DEG,
    counts_to_deg,
)
from services.controller.config import SafetyConfig

log = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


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


def displacement_bound_mm(q_deg: FloatArray, delta_deg: FloatArray) -> float:
    """An upper bound on how far any point of the links moves when the joints turn by
    `delta_deg` into the configuration `q_deg` (mm).

    Turn the elbow first, then the shoulder, then the base.  A joint turning by δ moves a
    point at distance r from its axis by at most r·|δ| (a chord is shorter than its arc), and
    the three moves add up (triangle inequality), so the bound is R1|δ1| + R2|δ2| + R3|δ3|
    with Ri the largest distance of a link point from axis i while it turns: R3 = L2 (the
    elbow moves the forearm only); R2 = max(L1, |fore-tip|), the fore-tip's distance from the
    origin depending on θ3 alone (the shoulder turns with the elbow already at q3); R1 = the
    largest horizontal reach of the elbow or the fore-tip, which depends on θ2, θ3 only (the
    base turns last).  The capsules' axes run straight between the origin, the elbow and the
    fore-tip, so no point of them is further from an axis than those.

    Args:
        q_deg: the configuration the joints turn into. Shape (3,).
        delta_deg: how far each joint turns. Shape (3,).
    """
    t2, t3 = math.radians(float(q_deg[1])), math.radians(float(q_deg[2]))
    fore = t2 + t3 - math.pi
    elbow_r = UPPER_ARM_MM * abs(math.cos(t2))
    tip_r = abs(UPPER_ARM_MM * math.cos(t2) + FOREARM_MM * math.cos(fore))
    tip_dist = math.sqrt(
        UPPER_ARM_MM**2 + FOREARM_MM**2 - 2.0 * UPPER_ARM_MM * FOREARM_MM * math.cos(t3)
    )
    levers = (max(elbow_r, tip_r), max(UPPER_ARM_MM, tip_dist), FOREARM_MM)
    return sum(r * math.radians(abs(float(d))) for r, d in zip(levers, delta_deg, strict=True))


def skin_deg(margin_mm: float) -> float:
    """The pose-independent form of `displacement_bound_mm`: how far (degrees, the Euclidean
    norm over the three joints) the arm may be from a checked configuration, in any pose,
    before its surface can leave the robot model's `margin_mm` skin.

    At worst R1 = R2 = L1 + L2 = 380 mm (stretched out) and R3 = L2 = 160 mm, and
    R1|δ1| + R2|δ2| + R3|δ3| ≤ ‖R‖·‖δ‖ (Cauchy–Schwarz) with ‖R‖ = 560.9 mm per radian,
    9.79 mm per degree: the 10 mm skin of §3.6 allows 1.02°.
    """
    lever_mm = math.sqrt(2.0 * REACH_MM**2 + FOREARM_MM**2)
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

    def implausible(self, counts: IntArray) -> str | None:
        """Why the reading cannot be the arm's configuration, or None."""
        q = counts_to_deg(counts)
        bad = np.flatnonzero((q < self._lo) | (q > self._hi))
        if not bad.size:
            return None
        return ", ".join(
            f"{JOINT_NAMES[j]} reads {q[j]:.1f}° (plausible {self._lo[j]:.0f}..{self._hi[j]:.0f}°)"
            for j in bad
        )


def nearest_on_segment(q_deg: FloatArray, a_deg: FloatArray, b_deg: FloatArray) -> FloatArray:
    """The point of the joint-space segment a → b nearest to `q_deg` (Euclidean, degrees)."""
    d = b_deg - a_deg
    length2 = float(d @ d)
    t = 0.0 if length2 == 0.0 else min(1.0, max(0.0, float((q_deg - a_deg) @ d) / length2))
    nearest: FloatArray = a_deg + t * d
    return nearest


@dataclass(frozen=True, slots=True)
class OffCourse:
    """The arm has been off its segments for the guard's `persist_s`.

    Args:
        moved_mm: how far that could have moved a point of its links (the bound).
        joint: the joint furthest off.
        reason: for the log and the COLLISION report.
    """

    moved_mm: float
    joint: int
    reason: str


class FollowingGuard:
    """Stops the arm when it leaves the straight segment it was commanded along.

    The segment runs from where the move set out (the previous move's target, or where the
    arm was when a locus came) to the move's target; the moves are coordinated to keep to it
    (coordination.py).  The arm is also allowed the previous segment, which it is still
    leaving when the next move begins (a via point counts as passed within the via
    tolerance, and a new locus finds the arm moving along the old one).  The deviation is
    the joint-space difference δ (degrees) from the nearest point of those segments; the arm
    is held (supervisor) when that could have moved a point of its links more than
    `margin_mm` (`displacement_bound_mm(q, δ)`; at worst 1.02° for the 10 mm skin,
    `skin_deg`): it is being pushed, is jammed while the others go on, has lost its drive or
    runs away, and its surface is still inside the safety skin of a configuration that was
    checked.

    It guards the moves of a locus, whose segments the planner and the controller's own check
    (locus_check.py) proved free.  Not the controller's own moves — parking, the idle swing,
    the retrace, holds — which run where the cell is free by design: measured in real time
    against the remote sim, the shoulder rises up to 2.6° under the balance spring when the
    servo takes over an arm that moved at zero drive (start-up, after a stop), which no
    segment guard could tell from a push.

    A reading off course counts only when it lasts `persist_s` of controller time, and a
    cycle that came late (over 1.5 periods after the last) restarts that count, as §7.4's
    collision rule discards a reading after too long an interval: late cycles leave the arm
    on a stale drive, and off its path for reasons of the link, not of the arm (measured
    against the remote sim at load 12 on two cores: 15–50 mm off on the first move, with most
    cycles late).  A jammed or pushed joint stays off while the servo keeps its rate.

    Args:
        margin_mm: how much of the robot model's safety skin the deviation may use.
        persist_s: how long the arm must stay off course before the guard trips.
    """

    def __init__(self, margin_mm: float, persist_s: float) -> None:
        self.margin_mm = margin_mm
        self._persist_s = persist_s
        self._off_since_s: float | None = None
        self.allowance_deg = skin_deg(margin_mm)
        """The least deviation (Euclidean, degrees) that can trip the guard, in any pose."""
        self._segments: list[tuple[FloatArray, FloatArray]] = []

    def command(self, start: IntArray, target: IntArray) -> None:
        """A new move (or hold) from `start` to `target` (calibrated counts)."""
        segment = (counts_to_deg(start), counts_to_deg(target))
        self._segments = [*self._segments[-1:], segment]

    def release(self) -> None:
        """No move commanded (stopped, faulted): nothing to guard."""
        self._segments = []

    def off_course(self, t_s: float, counts: IntArray, on_time: bool) -> OffCourse | None:
        """How the arm has left its segments (for `persist_s` up to controller time `t_s`),
        or None; `on_time`: this cycle came at its period."""
        if not self._segments or not on_time:
            self._off_since_s = None
            return None
        q = counts_to_deg(counts)
        nearest = [nearest_on_segment(q, a, b) for a, b in self._segments]
        moved_mm = min(displacement_bound_mm(q, q - p) for p in nearest)
        if moved_mm <= self.margin_mm:
            self._off_since_s = None
            return None
        if self._off_since_s is None:
            self._off_since_s = t_s
        if t_s - self._off_since_s < self._persist_s - 1e-9:
            return None
        a, b = self._segments[-1]
        best = min(nearest, key=lambda p: float(np.linalg.norm(q - p)))
        off = float(np.linalg.norm(q - best))
        self._off_since_s = None
        return OffCourse(
            moved_mm,
            int(np.argmax(np.abs(q - best))),
            f"{off:.2f}° ({moved_mm:.1f} mm) off the segment {np.round(a, 1).tolist()} -> "
            f"{np.round(b, 1).tolist()} at {np.round(q, 2).tolist()} "
            f"(allowed {self.margin_mm:g} mm)",
        )
