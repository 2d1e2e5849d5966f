"""The Mitsubishi RM-501's first three joints: constants and vectorised forward kinematics.

Frame (docs/ARCHITECTURE.md §3, dissertation §3.6): origin at the shoulder/base joint centre,
X front-to-back, Y along the bench, Z up.  Angles are degrees at every public
boundary; arrays have configurations in rows and the joints (θ1 base, θ2 shoulder,
θ3 elbow) in columns.

    Elbow   = L1·(cos θ1 cos θ2, sin θ1 cos θ2, sin θ2)
    ForeTip = Elbow + L2·(cos θ1 cos(θ2+θ3−180°), sin θ1 cos(θ2+θ3−180°), sin(θ2+θ3−180°))
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

UPPER_ARM_MM = 220.0
FOREARM_MM = 160.0
REACH_MM = UPPER_ARM_MM + FOREARM_MM

JOINT_NAMES = ("base", "shoulder", "elbow")
LOWER_DEG: tuple[float, float, float] = (-150.0, -30.0, 90.0)
UPPER_DEG: tuple[float, float, float] = (150.0, 110.0, 180.0)
PARK_DEG: tuple[float, float, float] = (0.0, 0.0, 180.0)

BENCH_Z_MM = -225.0
COUNTS_PER_DEG: tuple[int, int, int] = (80, 83, 80)
"""Encoder counts per degree, base / shoulder / elbow (dissertation §3.7).  The one
definition: convert positions with `deg_to_counts` and `counts_to_deg`."""
_COUNTS_PER_DEG = np.asarray(COUNTS_PER_DEG, dtype=np.float64)
_COUNTS_PER_DEG.setflags(write=False)


def deg_to_counts(q_deg: npt.ArrayLike) -> IntArray:
    """Joint angles in degrees (..., 3) → the nearest calibrated encoder counts."""
    return np.rint(np.asarray(q_deg, dtype=np.float64) * _COUNTS_PER_DEG).astype(np.int64)


def counts_to_deg(counts: npt.ArrayLike) -> FloatArray:
    """Calibrated encoder counts (..., 3) → joint angles in degrees.

    The map is linear, so it also turns a change or a rate in counts (per period, per
    second) into the same in degrees.
    """
    return np.asarray(counts, dtype=np.float64) / _COUNTS_PER_DEG


@dataclass(frozen=True, slots=True)
class RobotModel:
    """The collision model: two capsules and a gripper sphere (docs/ARCHITECTURE.md §3).

    Radii include the 10 mm safety margin of §3.6.

    Args:
        upper_arm_radius_mm: capsule from the origin to the elbow (§4.10: 80 mm).
        forearm_radius_mm: capsule from the elbow to the fore-tip.
        gripper_radius_mm: sphere centred on the fore-tip.
    """

    upper_arm_radius_mm: float = 80.0
    forearm_radius_mm: float = 60.0
    gripper_radius_mm: float = 60.0

    def __post_init__(self) -> None:
        for name in ("upper_arm_radius_mm", "forearm_radius_mm", "gripper_radius_mm"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


DEFAULT_MODEL = RobotModel()
"""The default collision model (immutable, so safe as a default argument)."""


def as_configurations(q_deg: npt.ArrayLike) -> FloatArray:
    """Coerce to shape (n, 3) float64 degrees; a single (3,) configuration becomes (1, 3)."""
    q = np.asarray(q_deg, dtype=np.float64)
    if q.ndim == 1:
        q = q[np.newaxis, :]
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"configurations must have shape (n, 3) or (3,), got {q.shape}")
    return q


def in_limits(q_deg: npt.ArrayLike, tol_deg: float = 1e-9) -> npt.NDArray[np.bool_]:
    """Whether each configuration lies inside the joint limits. Shape (n,)."""
    q = as_configurations(q_deg)
    lo = np.asarray(LOWER_DEG) - tol_deg
    hi = np.asarray(UPPER_DEG) + tol_deg
    return np.asarray(np.all((q >= lo) & (q <= hi), axis=1))


def elbow_and_foretip(q_deg: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Elbow and fore-tip positions in mm, each of shape (n, 3)."""
    q = np.radians(as_configurations(q_deg))
    t1, t2, t3 = q[:, 0], q[:, 1], q[:, 2]
    c1, s1 = np.cos(t1), np.sin(t1)
    r_elbow = UPPER_ARM_MM * np.cos(t2)
    elbow = np.stack([r_elbow * c1, r_elbow * s1, UPPER_ARM_MM * np.sin(t2)], axis=1)
    fore = t2 + t3 - np.pi
    r_fore = FOREARM_MM * np.cos(fore)
    foretip = elbow + np.stack([r_fore * c1, r_fore * s1, FOREARM_MM * np.sin(fore)], axis=1)
    return elbow, foretip


def inverse_kinematics_deg(
    foretip_mm: npt.ArrayLike, t1_hint_deg: float | None = None
) -> FloatArray:
    """Joint angles (3,) that put the fore-tip at a point (elbow above the line shoulder → tip).

    Raises:
        ValueError: the point is out of the arm's reach.
    """
    x, y, z = (float(v) for v in np.asarray(foretip_mm, dtype=np.float64).reshape(3))
    r = math.hypot(x, y)
    t1 = math.degrees(math.atan2(y, x)) if r > 1e-9 or t1_hint_deg is None else t1_hint_deg
    d = math.hypot(r, z)
    cos3 = (UPPER_ARM_MM**2 + FOREARM_MM**2 - d * d) / (2 * UPPER_ARM_MM * FOREARM_MM)
    if not -1.0 <= cos3 <= 1.0:
        raise ValueError(f"point {(x, y, z)} mm is out of the arm's reach")
    t3 = math.acos(cos3)
    alpha = math.atan2(FOREARM_MM * math.sin(t3), UPPER_ARM_MM - FOREARM_MM * math.cos(t3))
    t2 = math.atan2(z, r) + alpha
    return np.array([t1, math.degrees(t2), math.degrees(t3)])


def link_points(q_deg: npt.ArrayLike, per_link: int = 8) -> FloatArray:
    """Points along both links, origin to fore-tip inclusive. Shape (n, 2·per_link + 1, 3)."""
    if per_link < 1:
        raise ValueError("per_link must be >= 1")
    elbow, foretip = elbow_and_foretip(q_deg)
    t = np.linspace(0.0, 1.0, per_link + 1)[np.newaxis, :, np.newaxis]
    upper = t[:, :-1] * elbow[:, np.newaxis, :]
    fore = elbow[:, np.newaxis, :] + t * (foretip - elbow)[:, np.newaxis, :]
    return np.concatenate([upper, fore], axis=1)
