"""The Peak Detector (§7.3–7.4): current transients and collisions from joint motor currents.

Transients (§7.3): four consecutive samples varying monotonically (the three forward
differences ∇i1, ∇i2, ∇i3 of one sign) with the gradient over the four samples
|∇T| = |Σ∇in| above the gradient constant kg.  The sign of ∇T is the transient marker
Tm = ±1 of the move in progress (the direction of the actuator drive).  A run of
overlapping windows counts as one transient.  Noise that flips the sign of a difference
breaks the run, so the window is re-tried on the next samples (§7.3: "a recalculation
took place in the next pass").

Collisions (§7.4):

* (a) by level: a counter of consecutive samples with |i| above the set level, reset by a
  reading below it; reaching the set number of readings is a collision.  Within the
  demand window after a NEW-DEMAND the level is raised by `demand_level_factor`, because
  starting and reversing joints draw large currents;
* (c) as the Overseer did: a transient that follows no NEW-DEMAND marker within the window
  is unexpected — a collision — unless the drive explains it.  The 1990 Overseer had only
  the NEW-DEMAND markers, and §7.5 reports false stops; our phase-plane servo changes its
  drive within a move (full drive, then braking onto the switching curve), and every such
  change is a current transient (170–180 in 40 s of a contact-free run on the sim's plant).
  So with the drive in force at each sample (MOTOR-CURRENTS `dacs`, read back from the DAC
  registers), a transient on a joint whose DAC changed by `drive_step` codes or more within
  `drive_window_s` before it is "driven": the servo's own doing.  One with a steady drive
  is a change of load — the arm met something (at a contact the motor stalls, its back-EMF
  vanishes and the current jumps within milliseconds).  Without `dacs` such a transient
  cannot be judged: it is counted ("unjudged") and never stops the arm.

Samples arrive in batches (MOTOR-CURRENTS); the last three samples and the counters are
carried across batches so that a transient or a level run split between batches is found —
only across batches that follow each other: after a gap (batches lost with a router outage,
a restarted sim) the old samples and the new ones would make a jump that never happened.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

GAP_PERIODS = 1.5
"""A batch that does not follow the last one within this many sample periods starts afresh."""


@dataclass(frozen=True, slots=True)
class PeakConfig:
    """Thresholds of the Peak Detector (all configuration, §7.3–7.4).

    Args:
        gradient_a: kg, the gradient constant over four samples, amperes.
        level_a: |VLevel|, the set current level for collisions, amperes.
        level_s: how long the current must stay above the level before a collision is
            assumed; Rtotalcount, the number of readings, is this × the sample rate.  The
            defaults suit the sim's RM-501 (1 kHz, 3 A amplifier limit): full-drive starts and
            reversals stay above 2 A for up to ~50 ms (longer with a slow servo link), a jammed
            joint for as long as it is driven.
        demand_window_s: how long after a NEW-DEMAND transients are expected.
        demand_level_factor: the level is this much higher inside the demand window.
        demand_lead_s: the window opens this long before the marker's time stamp (the
            marker and the currents travel separately).
        drive_step: a DAC change of at least this many codes explains a transient (§7.4c).
        drive_window_s: ... if it came at most this long before the transient.
    """

    gradient_a: float = 0.4
    level_a: float = 2.0
    level_s: float = 0.25
    demand_window_s: float = 0.25
    demand_level_factor: float = 1.4
    demand_lead_s: float = 0.02
    drive_step: int = 8
    drive_window_s: float = 0.04

    def __post_init__(self) -> None:
        if self.gradient_a <= 0 or self.level_a <= 0 or self.level_s <= 0:
            raise ValueError("gradient_a, level_a and level_s must be > 0")
        if self.demand_window_s < 0 or self.demand_level_factor < 1:
            raise ValueError("demand_window_s must be >= 0 and demand_level_factor >= 1")
        if self.drive_step < 1 or self.drive_window_s <= 0:
            raise ValueError("drive_step must be >= 1 and drive_window_s > 0")


@dataclass(frozen=True, slots=True)
class PeakEvent:
    """What the detector found.

    Args:
        kind: "transient" (expected: follows a NEW-DEMAND: a §7.3 marker), "driven" (the
            drive changed just before it), "unjudged" (neither, and no drive known) or
            "collision".
        joint: 0 base, 1 shoulder, 2 elbow.
        t: time of the sample that completed the detection.
        marker: the transient marker Tm (+1 / −1), 0 for level collisions.
        move: the move of the latest NEW-DEMAND (−1 if none).
        reason: for collisions, "level" or "unexpected transient".
    """

    kind: str
    joint: int
    t: float
    marker: int
    move: int
    reason: str = ""


def _run_lengths(over: npt.NDArray[np.bool_], carry: int) -> npt.NDArray[np.int64]:
    """Length of the run of True ending at each sample (the run before the batch: `carry`)."""
    idx = np.arange(1, len(over) + 1)
    last_false = np.maximum.accumulate(np.where(~over, idx, 0))
    runs = idx - last_false
    runs[last_false == 0] += carry
    return runs


class PeakDetector:
    """Streaming detector over the three joint currents."""

    def __init__(self, cfg: PeakConfig, joints: int = 3) -> None:
        self.cfg = cfg
        self.joints = joints
        self._tail = np.zeros((0, joints))
        self._tail_t = np.zeros(0)
        self._in_run = np.zeros(joints, dtype=np.int64)  # sign of the transient run in progress
        self._level_run = np.zeros(joints, dtype=np.int64)
        self._demand_t = -np.inf
        self._move = -1
        self._drive = np.zeros((0, joints))  # the drive of the last drive_window_s of samples
        self._drive_t = np.zeros(0)
        self.counts = {"transient": 0, "driven": 0, "unjudged": 0, "collision": 0, "gaps": 0}

    def new_demand(self, move: int, t: float) -> None:
        """The controller generated a new destination (NEW-DEMAND marker)."""
        self._demand_t = t
        self._move = move

    def _expected(self, t: FloatArray) -> npt.NDArray[np.bool_]:
        return (t >= self._demand_t - self.cfg.demand_lead_s) & (
            t <= self._demand_t + self.cfg.demand_window_s
        )

    def feed(
        self, t0: float, rate_hz: float, samples: npt.ArrayLike, dacs: npt.ArrayLike = ()
    ) -> list[PeakEvent]:
        """Process one batch of samples (rows t0 + i / rate_hz, one column per joint) and,
        if known, the drive (DAC codes) in force at each sample (same rows, or empty).

        Raises:
            ValueError: a bad rate, non-finite currents, or drive rows that do not match.
        """
        s = np.asarray(samples, dtype=np.float64).reshape(-1, self.joints)
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if not np.all(np.isfinite(s)):
            raise ValueError("motor currents must be finite")
        drive = np.asarray(dacs, dtype=np.float64).reshape(-1, self.joints)
        if len(drive) not in (0, len(s)):
            raise ValueError(f"{len(drive)} rows of drive for {len(s)} samples of current")
        t_new = t0 + np.arange(len(s)) / rate_hz
        if len(self._tail_t) and not 0.0 < t0 - self._tail_t[-1] <= GAP_PERIODS / rate_hz:
            self._restart()  # samples lost, or a restarted sender: nothing to stitch to
        self._remember_drive(t_new, drive)
        count = max(1, int(round(self.cfg.level_s * rate_hz)))
        events = self._levels(t_new, s, count) + self._transients(t_new, s, judged=len(drive) > 0)
        self._forget_drive()
        keep = min(3, len(self._tail) + len(s))
        self._tail = np.vstack([self._tail, s])[-keep:] if keep else self._tail
        self._tail_t = np.concatenate([self._tail_t, t_new])[-keep:] if keep else self._tail_t
        for e in events:
            self.counts[e.kind] += 1
            if e.kind == "collision":
                level = logging.WARNING if e.reason == "level" else logging.DEBUG
                log.log(level, "collision on joint %d at t=%.3f: %s", e.joint, e.t, e.reason)
        return sorted(events, key=lambda e: e.t)

    def _levels(self, t: FloatArray, s: FloatArray, count: int) -> list[PeakEvent]:
        level = np.where(
            self._expected(t), self.cfg.level_a * self.cfg.demand_level_factor, self.cfg.level_a
        )
        over = np.abs(s) > level[:, np.newaxis]
        events: list[PeakEvent] = []
        for j in range(self.joints):
            runs = _run_lengths(over[:, j], int(self._level_run[j]))
            for i in np.flatnonzero(runs == count):
                events.append(PeakEvent("collision", j, float(t[i]), 0, self._move, "level"))
            if len(runs):
                self._level_run[j] = int(runs[-1])
        return events

    def _restart(self) -> None:
        """Forget the samples before: a transient or a level run never spans a gap."""
        self._tail, self._tail_t = self._tail[:0], self._tail_t[:0]
        self._in_run[:] = 0
        self._level_run[:] = 0
        self._drive, self._drive_t = self._drive[:0], self._drive_t[:0]
        self.counts["gaps"] += 1

    def _remember_drive(self, t_new: FloatArray, drive: FloatArray) -> None:
        """Add the batch's drive to the last `drive_window_s` of the ones before (a batch
        without it: none known); `_forget_drive` trims it once the batch is judged."""
        if not len(drive):
            self._drive, self._drive_t = drive, t_new[:0]
            return
        self._drive = np.vstack([self._drive, drive])
        self._drive_t = np.concatenate([self._drive_t, t_new])

    def _forget_drive(self) -> None:
        t = self._drive_t
        if len(t):
            keep = t >= t[-1] - self.cfg.drive_window_s - 1e-9
            self._drive, self._drive_t = self._drive[keep], t[keep]

    def _driven(self, joint: int, t: float) -> bool:
        """Whether the joint's drive changed by `drive_step` within `drive_window_s` before t."""
        near = (self._drive_t >= t - self.cfg.drive_window_s - 1e-9) & (self._drive_t <= t)
        d = self._drive[near, joint]
        return bool(d.size) and float(d.max() - d.min()) >= self.cfg.drive_step

    def _transients(self, t_new: FloatArray, s_new: FloatArray, judged: bool) -> list[PeakEvent]:
        s = np.vstack([self._tail, s_new])
        t = np.concatenate([self._tail_t, t_new])
        if len(s) < 4:
            return []
        d = np.diff(s, axis=0)
        sign = np.sign(d)
        mono = (sign[:-2] == sign[1:-1]) & (sign[1:-1] == sign[2:]) & (sign[2:] != 0)
        grad = s[3:] - s[:-3]  # ∇T = Σ of the three differences
        hit = mono & (np.abs(grad) > self.cfg.gradient_a)
        marker = np.where(hit, np.sign(grad), 0).astype(np.int64)
        t_end = t[3:]
        events: list[PeakEvent] = []
        for j in range(self.joints):
            # One event per run of windows with one marker; a run may go on from the last batch.
            prev = np.concatenate([[self._in_run[j]], marker[:-1, j]])
            starts = np.flatnonzero((marker[:, j] != 0) & (marker[:, j] != prev))
            for i in starts:
                te = float(t_end[i])
                m = int(marker[i, j])
                if self._expected(np.array([te]))[0]:
                    events.append(PeakEvent("transient", j, te, m, self._move))
                elif not judged:
                    events.append(PeakEvent("unjudged", j, te, m, self._move))
                elif self._driven(j, te):
                    events.append(PeakEvent("driven", j, te, m, self._move))
                else:
                    events.append(
                        PeakEvent("collision", j, te, m, self._move, "unexpected transient")
                    )
            self._in_run[j] = int(marker[-1, j])
        return events
