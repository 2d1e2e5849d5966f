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

import numpy as np
import numpy.typing as npt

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
