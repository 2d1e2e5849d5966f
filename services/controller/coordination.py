"""Coordinated moves: the joints keep to the straight joint-space segment the planner checked.

The fig 3.17 law drives each joint on its own at full speed, so on a diagonal move the
shorter joints arrive first and the arm strays from the straight segment between the two
configurations: by 24° on the fig 7.6 path and by 1.4–2.4° even on the planner's 5° steps
(measured in lock-step against the sim's plant) — more than the robot model's 10 mm safety
skin allows (1.02°, `safety.skin_deg`).  The segment is what the planner and the
controller's own locus check proved free.

So each move has a *leader*, the joint that needs longest at full speed; every other joint
(a *follower*) is given a target on the segment at the leader's progress s, plus the lead
the phase-plane law needs to run at the speed the segment asks of it (the switching curve:
speed v at error K + v²/2a, so a follower aimed that far ahead runs at v and sits on the
segment).  The leader is aimed the full-speed lead ahead, so it runs flat out while the
followers keep up; its lead shrinks as one falls behind, so it waits for a joint that cannot
keep up (the shoulder lifting against gravity).  No target passes its own destination.

Coordinated, the same paths keep within 0.45° of their segments (0.85° where the shoulder
lifts against gravity on 5° pass-through steps; corners cut within the via tolerance
included) in about the same time (fig 7.6: 3.85 s against 3.55 s).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from services.controller.luts import LawParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_MIN_LEADER_COUNTS = 1.0
"""A move whose leader travels less than this is not coordinated (nothing to keep to)."""
_STOPPED_CPP = 1.0
"""A braking phase ends when every joint moves less than this per period."""


def lead_counts(
    params: tuple[LawParams, LawParams, LawParams], speed_cpp: FloatArray
) -> FloatArray:
    """Per joint, how far ahead of the joint its target must be for the law to run it at a speed.

    Where the drive d gives the speed d·v_full, the far region's drive equals the wanted
    speed's when the switching curve's speed √(v_c² + 2a(|e| − K)) is v·(1/d_max + 1/b) /
    (1 + 1/b) (b the speed band; v itself for a full-drive table): |e| = K + (that² − v_c²)/2a.
    A slow joint sits in the proportional band instead (K·v, a blend for v < 1 count per
    period).  A creep table (the irrelevant stop of a pass-through point) keeps its creep drive
    down to zero error, which the band would add to: its lead is the curve's part alone
    (measured on the planner's 5° steps: 0.4° off the segment, against 1° with the band).

    Args:
        params: each joint's law in force.
        speed_cpp: each joint's wanted speed, counts per period (≥ 0). Shape (3,).
    """
    k = np.array([p.prop_band_counts for p in params])
    a = np.array([p.decel_cpp2 for p in params])
    vc = np.array([p.creep_speed_cpp for p in params])
    band = np.array([p.speed_band for p in params])
    dmax = np.array([p.drive_max for p in params])
    creeping = np.array([p.creep > 0 for p in params])
    v = np.asarray(speed_cpp, dtype=np.float64)
    curve = v * (1.0 / dmax + 1.0 / band) / (1.0 + 1.0 / band)
    to_go = np.maximum(curve**2 - vc**2, 0.0) / (2.0 * a)
    lead: FloatArray = np.where(creeping, to_go, k * np.minimum(1.0, v) + to_go)
    return lead


def stopping_point(
    counts: IntArray, rate_cpp: FloatArray, params: tuple[LawParams, LawParams, LawParams]
) -> FloatArray:
    """Where each joint stops braking from `rate_cpp` at its law's deceleration (counts)."""
    decel = np.array([p.decel_cpp2 for p in params])
    stop: FloatArray = counts + rate_cpp * np.abs(rate_cpp) / (2.0 * decel)
    return stop


class SegmentTracker:
    """Per-cycle targets that keep a move on its straight segment.

    A move that begins while the arm is still moving across it (a new locus arriving during
    the idle swing, a sharp corner) first brakes each joint onto its stopping point — along
    the way the arm was going, which its previous segment covers — and then sets out along
    the segment from where it stopped (`rebased` tells the caller where).

    Args:
        laws: the optimum law of each joint (its full speed picks the leader).
        cross_stop_counts: a move begins with braking when the arm's motion across it (or
            backwards along it) would carry it further than this before it stops.
        wait_counts: the leader stops pressing on when a follower lags this far behind it
            (counts, along the segment).
    """

    def __init__(
        self,
        laws: tuple[LawParams, LawParams, LawParams],
        cross_stop_counts: float,
        wait_counts: float,
    ) -> None:
        self._full = np.array([law.full_speed_cpp for law in laws])
        self._band = np.array([law.prop_band_counts for law in laws])
        self._params = laws
        self._cross_stop = cross_stop_counts
        self._wait = wait_counts
        self._start = np.zeros(3)
        self._delta = np.zeros(3)
        self._target = np.zeros(3, dtype=np.int64)
        self._leader = -1
        self.braking_to: IntArray | None = None
        """Where the joints are braking to before the move sets out (None: not braking)."""
        self.rebased: IntArray | None = None
        """Set (once) when a braking phase ends: the move's segment now starts here."""

    def begin(
        self,
        start: IntArray,
        target: IntArray,
        params: tuple[LawParams, LawParams, LawParams],
        counts: IntArray,
        rate_cpp: FloatArray,
    ) -> None:
        """A new move from `start` (the previous target, or the arm) to `target`.

        Args:
            params: each joint's law in force for the move (the strategic level's tables).
            counts: where the arm is. Shape (3,).
            rate_cpp: how it moves, counts per period. Shape (3,).
        """
        self._params = params
        self._target = target.copy()
        self.rebased = None
        self.braking_to = None
        self._set_out(start)
        d = self._delta
        length = float(np.linalg.norm(d))
        along = d / length if length > 0 else np.zeros(3)
        forward = max(0.0, float(rate_cpp @ along)) * along
        across = stopping_point(counts, rate_cpp - forward, params) - counts
        if float(np.linalg.norm(across)) > self._cross_stop:
            self.braking_to = np.rint(stopping_point(counts, rate_cpp, params)).astype(np.int64)

    def _set_out(self, start: IntArray) -> None:
        self._start = start.astype(np.float64)
        self._delta = (self._target - start).astype(np.float64)
        self._leader = int(np.argmax(np.abs(self._delta) / self._full))
        if abs(self._delta[self._leader]) < _MIN_LEADER_COUNTS:
            self._leader = -1

    def targets(self, counts: IntArray, rate_cpp: FloatArray) -> IntArray:
        """This cycle's per-joint targets. Shape (3,)."""
        if self.braking_to is not None:
            if np.all(np.abs(rate_cpp) <= _STOPPED_CPP):
                self.braking_to = None
                self.rebased = counts.copy()
                self._set_out(counts)
            else:
                return self.braking_to
        lead = self._leader
        if lead < 0:
            return self._target
        d = self._delta
        moving = np.abs(d) > self._band  # (a joint that barely moves sets no pace)
        moving[lead] = True
        progress = np.clip((counts - self._start) / np.where(moving, d, 1.0), 0.0, 1.0)
        s = float(progress[lead])
        s_rate = max(0.0, float(rate_cpp[lead]) / d[lead])
        speed = s_rate * np.abs(d)
        # the leader runs at full speed while the followers keep up, and slows down for one
        # that falls behind: from half `wait_counts` along the segment to none at `wait_counts`
        # (a follower still short of the segment's start counts as behind it too)
        raw = (counts - self._start) / np.where(moving, d, 1.0)
        behind = (s - float(np.minimum(progress, raw)[moving].min())) * float(np.linalg.norm(d))
        pace = float(np.clip(2.0 - 2.0 * behind / self._wait, 0.0, 1.0))
        speed[lead] = self._full[lead] * pace
        sign = np.sign(d)
        aim = self._start + s * d + sign * lead_counts(self._params, speed)
        if pace == 1.0:
            aim[lead] = self._target[lead]  # nobody to wait for: straight to its destination
        # never past the destination (in the direction of the move)
        aim = np.where(sign * (aim - self._target) > 0, self._target, aim)
        return np.rint(aim).astype(np.int64)
