"""Movement detection and debouncing (§5.5 "Detection of Movement").

The 1990 program kept each object's first row and column and tested later scans against
limits around them; outside the limits, the object had moved.  Here every object's centre
is compared with the picture last reported: objects are paired by an optimal assignment
(scipy linear_sum_assignment) on centre distance; a pair farther apart than
`move_limit_mm`, or recognised as a different template, has moved; an object with no
partner within `match_radius_mm` has appeared, a reported one with none has gone.

A change is reported only after it has persisted over `debounce_frames` consecutive
frames, so that noise never triggers a re-plan; the report carries the time of the first
frame that showed it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from cell.obstacles import Obstacle
from services.vision.config import EventsConfig
from services.vision.pipeline import Region

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Detection:
    """One recognised object in one frame.

    Args:
        name: template name or "unknown".
        error: average error to that template (inf when there are no templates).
        region: what the pipeline measured.
        model: the obstacle model handed to the Data Processor.
    """

    name: str
    error: float
    region: Region
    model: Obstacle

    @property
    def centre_mm(self) -> tuple[float, float]:
        """Measured centre of the object."""
        return self.region.centre_mm


@dataclass(frozen=True, slots=True)
class Change:
    """A change that has persisted: what the picture now holds and why it changed.

    Args:
        reason: "appeared", "moved" or "removed".
        frame_t: Frame.t of the first frame that showed the change.
        detections: the new picture.
    """

    reason: str
    frame_t: float
    detections: tuple[Detection, ...]


def _pairs(
    now: Sequence[Detection], before: Sequence[Detection], cfg: EventsConfig
) -> list[tuple[int, int, float]]:
    """(index in now, index in before, centre distance) of objects that are the same one."""
    if not now or not before:
        return []
    a = np.array([d.centre_mm for d in now])
    b = np.array([d.centre_mm for d in before])
    dist = np.linalg.norm(a[:, np.newaxis, :] - b[np.newaxis, :, :], axis=2)
    rows, cols = linear_sum_assignment(dist)
    return [
        (int(r), int(c), float(dist[r, c]))
        for r, c in zip(rows, cols, strict=True)
        if dist[r, c] <= cfg.match_radius_mm
    ]


def _unchanged(now: Detection, before: Detection, dist_mm: float, cfg: EventsConfig) -> bool:
    return dist_mm <= cfg.move_limit_mm and now.name == before.name


def compare(now: Sequence[Detection], before: Sequence[Detection], cfg: EventsConfig) -> str | None:
    """The reason `now` differs from `before`, or None if it does not.

    Returns:
        "appeared", "moved" or "removed": the first that applies, in that order.
    """
    pairs = _pairs(now, before, cfg)
    if len(pairs) < len(now):
        return "appeared"
    if not all(_unchanged(now[r], before[c], d, cfg) for r, c, d in pairs):
        return "moved"
    if len(before) > len(now):
        return "removed"
    return None


class ChangeDetector:
    """Holds the picture last reported and the candidate change being debounced.

    Args:
        cfg: limits and the debounce length.
    """

    def __init__(self, cfg: EventsConfig) -> None:
        self.cfg = cfg
        self.reported: tuple[Detection, ...] = ()
        self._candidate: tuple[Detection, ...] | None = None
        self._first_t = 0.0
        self._count = 0

    def update(self, detections: Sequence[Detection], frame_t: float) -> Change | None:
        """Feed one frame's detections; a Change once a difference has persisted long enough."""
        now = tuple(detections)
        reason = compare(now, self.reported, self.cfg)
        if reason is None:
            if self._candidate is not None:
                log.debug("change not confirmed after %d frame(s): noise", self._count)
            self._candidate, self._count = None, 0
            return None
        if self._candidate is None or compare(now, self._candidate, self.cfg) is not None:
            self._candidate, self._first_t, self._count = now, frame_t, 0
        self._count += 1
        if self._count < self.cfg.debounce_frames:
            return None
        self.reported, self._candidate, self._count = self._keep_unchanged(now), None, 0
        return Change(reason=reason, frame_t=self._first_t, detections=self.reported)

    def _keep_unchanged(self, now: tuple[Detection, ...]) -> tuple[Detection, ...]:
        """Objects that did not move keep their reported detection (and model), so that the
        Data Processor can reuse their BLOCKED units when only another object changed."""
        kept = list(now)
        for r, c, d in _pairs(now, self.reported, self.cfg):
            if _unchanged(now[r], self.reported[c], d, self.cfg):
                kept[r] = self.reported[c]
        return tuple(kept)
