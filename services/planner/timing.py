"""Time parametrisation of a path within joint velocity and acceleration limits.

So that an adaption is measured in seconds of motion (§1.6: "improve the robot performance
in terms of some dynamic criteria, for example time"), a path gets a motion time from a
simplified dynamic model — the three effects §8.6 found dominant on the RM-501:

(i) base friction grows as the arm leaves the balanced pose (θ2 = 0°, θ3 = 180°): the rear
    section housing the motors loads the base gearbox when the arm is raised or folded; the
    base speed limit falls by ``base_friction`` × the arm's "unbalance" (1 − horizontal
    reach / full reach, clipped to [0, 1]);
(ii) the balance spring, and (iii) the gravity load of θ3 on θ2: the spring is taken to
    cancel the upper arm's weight, so the shoulder's speed limit falls by
    ``shoulder_gravity`` × the forearm's moment about the shoulder relative to its maximum
    (arm straight out).  The elbow's limit is constant.

A *run* is the stretch between two stops (START, a vital via point, GOAL: the controller
stops there; §6.5 goal/via tolerances).  Non-vital via points are passed without stopping
(§7.3 irrelevant stops, low-speed passage).  Each run is a trapezoid: cruise time
∫ ds / v(q) for the slowest joint of each segment (the slowest joint sets the time), plus one
acceleration and one deceleration ramp, or the triangle profile for runs too short to reach
cruise.  Constants are configuration (`TimingConfig`); the defaults put the §8.7 test paths
near the dissertation's measured times (see README).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.robot import FOREARM_MM, REACH_MM, UPPER_ARM_MM

FloatArray = npt.NDArray[np.float64]

_SAMPLES_PER_SEGMENT = 33


@dataclass(frozen=True, slots=True)
class TimingConfig:
    """Joint limits of the time model.

    Args:
        speed_deg_s: top joint speeds (base, shoulder, elbow) in the best configuration.
        accel_deg_s2: joint accelerations.
        base_friction: fractional base slow-down at full unbalance (§8.6 i).
        shoulder_gravity: fractional shoulder slow-down at full gravity moment (§8.6 iii).
    """

    speed_deg_s: tuple[float, float, float] = (74.0, 70.0, 120.0)
    accel_deg_s2: tuple[float, float, float] = (200.0, 200.0, 300.0)
    base_friction: float = 0.22
    shoulder_gravity: float = 0.3

    def __post_init__(self) -> None:
        if min(self.speed_deg_s) <= 0 or min(self.accel_deg_s2) <= 0:
            raise ValueError("joint speeds and accelerations must be > 0")
        if not (0 <= self.base_friction < 1 and 0 <= self.shoulder_gravity < 1):
            raise ValueError("base_friction and shoulder_gravity must be in [0, 1)")


def speed_limits(q_deg: npt.ArrayLike, cfg: TimingConfig) -> FloatArray:
    """Joint speed limits (n, 3) in deg/s at configurations (n, 3)."""
    q = np.radians(np.asarray(q_deg, dtype=np.float64).reshape(-1, 3))
    t2, fore = q[:, 1], q[:, 1] + q[:, 2] - np.pi
    reach = UPPER_ARM_MM * np.cos(t2) + FOREARM_MM * np.cos(fore)
    unbalance = np.clip(1.0 - reach / REACH_MM, 0.0, 1.0)
    # The balance spring cancels the upper arm's own weight (§8.6 ii: C ≈ B); what is left is
    # the forearm's moment about the shoulder (its centre at mid-length), relative to its maximum.
    moment = np.abs(UPPER_ARM_MM * np.cos(t2) + FOREARM_MM / 2 * np.cos(fore))
    moment /= UPPER_ARM_MM + FOREARM_MM / 2
    v = np.empty_like(q)
    v[:, 0] = cfg.speed_deg_s[0] * (1.0 - cfg.base_friction * unbalance)
    v[:, 1] = cfg.speed_deg_s[1] * (1.0 - cfg.shoulder_gravity * np.clip(moment, 0.0, 1.0))
    v[:, 2] = cfg.speed_deg_s[2]
    return v


def segment_cruise_s(path_deg: npt.ArrayLike, cfg: TimingConfig) -> FloatArray:
    """Per segment, ∫ ds / v(q) for the slowest joint: the time at the speed limits (m,)."""
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros(0)
    d = np.diff(p, axis=0)
    t = (np.arange(_SAMPLES_PER_SEGMENT) + 0.5) / _SAMPLES_PER_SEGMENT
    q = p[:-1, np.newaxis, :] + t[np.newaxis, :, np.newaxis] * d[:, np.newaxis, :]
    inv_v = 1.0 / speed_limits(q.reshape(-1, 3), cfg).reshape(q.shape)
    per_joint = np.abs(d) * inv_v.mean(axis=1)  # midpoint rule for ∫ |dθ| / v
    return np.asarray(per_joint.max(axis=1))


def motion_time_s(
    path_deg: npt.ArrayLike,
    cfg: TimingConfig,
    stops: Sequence[int] | None = None,
    speed_scale: Sequence[float] | None = None,
) -> float:
    """Motion time of a path that stops at the points `stops` (default: every point).

    Args:
        path_deg: configurations (n, 3).
        cfg: the time model.
        stops: indices of points where the arm comes to rest (0 and n−1 always are).
        speed_scale: per segment, the fraction of the speed limits used (e.g. 1/3 for the
            §6.2 approach); default 1.
    """
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    if n < 2:
        return 0.0
    rests = sorted({0, n - 1, *(range(n) if stops is None else stops)})
    cruise = segment_cruise_s(p, cfg)
    if speed_scale is not None:
        scale = np.asarray(speed_scale, dtype=np.float64)
        if scale.shape != cruise.shape or np.any(~(scale > 0)):
            raise ValueError(f"speed_scale needs {len(cruise)} values > 0")
        cruise = cruise / scale
    v = np.asarray(cfg.speed_deg_s)
    a = np.asarray(cfg.accel_deg_s2)
    total = 0.0
    for i, j in zip(rests[:-1], rests[1:], strict=True):
        dist = np.abs(np.diff(p[i : j + 1], axis=0)).sum(axis=0)
        # Extra time of the ramps over pure cruise, per joint: v/a for a trapezoid, and
        # 2√(D/a) − D/v for a triangle that never reaches cruise.
        ramp = np.where(dist >= v * v / a, v / a, 2.0 * np.sqrt(dist / a) - dist / v)
        total += float(cruise[i:j].sum() + ramp[dist > 0].max(initial=0.0))
    return total
