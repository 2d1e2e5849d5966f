"""Distances between the robot model (two capsules and a gripper sphere) and obstacles.

A capsule's clearance is the smallest signed distance from its centre segment to
the obstacle minus its radius.  For a convex obstacle the signed distance is a
convex function of the position along the segment, so a golden-section search
finds its minimum; the value at the best point is an upper bound and, because the
signed distance is 1-Lipschitz, subtracting ``segment length × final bracket width``
gives a lower bound (≤ 0.02 mm below the true value with `GOLDEN_ITERATIONS`).
Public functions return the lower bound: a clearance is never over-estimated.
Spheres and the bench half-space have closed forms; a `Slice` (not convex) is
covered by convex pieces (`Slice.convex_pieces`), again never over-estimating a gap;
its penetration depths are only indicative (the sign is right: <= 0 is contact).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from cell.obstacles import HalfSpace, Obstacle, Slice, Sphere
from cell.robot import BENCH_Z_MM, DEFAULT_MODEL, RobotModel, elbow_and_foretip

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

GOLDEN_ITERATIONS = 22
"""Golden-section steps: bracket 0.618^23 ≈ 1.6e-5 of the link, < 0.004 mm on 220 mm."""

_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0
LINKS = ("upper_arm", "forearm", "gripper")


def radii_mm(model: RobotModel) -> FloatArray:
    """The radii of the three parts, in `LINKS` order. Shape (3,)."""
    return np.array([model.upper_arm_radius_mm, model.forearm_radius_mm, model.gripper_radius_mm])


def _golden(
    obstacle: Obstacle, a: FloatArray, b: FloatArray, iterations: int = GOLDEN_ITERATIONS
) -> tuple[FloatArray, FloatArray]:
    """Bounds of min over t in [0, 1] of sd(a + t(b − a)) for a convex obstacle.

    The signed distance is convex along the segment, so a golden-section search brackets
    the minimiser.  Returns (lower bound of that minimum, sd at the best point found).
    """
    d = b - a
    n = a.shape[0]

    def f(t: FloatArray) -> FloatArray:
        return obstacle.signed_distance(a + t[:, None] * d)

    lipschitz = np.linalg.norm(d, axis=-1)
    lo = np.zeros(n)
    hi = np.ones(n)
    x1 = hi - _INV_PHI
    x2 = lo + _INV_PHI
    f1 = f(x1)
    f2 = f(x2)
    for _ in range(iterations):
        left = f1 < f2  # the minimum lies in [lo, x2]
        hi = np.where(left, x2, hi)
        lo = np.where(left, lo, x1)
        x_new = np.where(left, hi - _INV_PHI * (hi - lo), lo + _INV_PHI * (hi - lo))
        f_new = f(x_new)
        x1, x2 = np.where(left, x_new, x2), np.where(left, x1, x_new)
        f1, f2 = np.where(left, f_new, f2), np.where(left, f1, f_new)
    best = np.minimum.reduce([f1, f2, f(np.zeros(n)), f(np.ones(n))])
    return best - lipschitz * (hi - lo), best


def segment_distance_bounds(
    obstacle: Obstacle, a: npt.ArrayLike, b: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds of the smallest signed distance from segments a→b to the obstacle.

    Args:
        obstacle: any obstacle model.
        a: segment starts. Shape (n, 3).
        b: segment ends. Shape (n, 3).

    Returns:
        (lower, upper), each shape (n,); equal for spheres and half-spaces.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if isinstance(obstacle, Sphere):  # closed form, per component (fast)
        cx, cy, cz = obstacle.centre_mm
        dx, dy, dz = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1], b[:, 2] - a[:, 2]
        ex, ey, ez = cx - a[:, 0], cy - a[:, 1], cz - a[:, 2]
        dd = np.maximum(dx * dx + dy * dy + dz * dz, 1e-300)
        t = np.clip((ex * dx + ey * dy + ez * dz) / dd, 0.0, 1.0)
        rx, ry, rz = ex - t * dx, ey - t * dy, ez - t * dz
        exact = np.sqrt(rx * rx + ry * ry + rz * rz) - obstacle.radius_mm
        return exact, exact
    if isinstance(obstacle, HalfSpace):  # linear along the segment: the lower end
        exact = np.minimum(a[:, 2], b[:, 2]) - obstacle.z_mm
        return exact, exact
    if isinstance(obstacle, Slice):  # the union of convex pieces; attained at a sample
        pieces = [_golden(piece, a, b)[0] for piece in obstacle.convex_pieces()]
        upper = np.minimum.reduce([obstacle.signed_distance(p) for p in (a, (a + b) / 2, b)])
        return np.minimum(np.minimum.reduce(pieces), upper), upper
    return _golden(obstacle, a, b)


def point_distance(obstacle: Obstacle, p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(lower, upper) signed distance of points (n, 3); a `Slice` uses its convex cover below."""
    if isinstance(obstacle, Slice):
        lower = np.minimum.reduce([piece.signed_distance(p) for piece in obstacle.convex_pieces()])
        return np.asarray(lower), obstacle.signed_distance(p)
    exact = obstacle.signed_distance(p)
    return exact, exact


def part_clearance_bounds(
    elbow: FloatArray, foretip: FloatArray, obstacles: Sequence[Obstacle], model: RobotModel
) -> tuple[FloatArray, FloatArray]:
    """Per-part clearance bounds (upper arm, forearm, gripper) over all obstacles.

    Args:
        elbow: elbow positions. Shape (n, 3).
        foretip: fore-tip positions. Shape (n, 3).
        obstacles: the obstacles (empty: +inf).
        model: the robot's radii.

    Returns:
        (lower, upper), each shape (n, 3); lower <= true clearance <= upper.
    """
    n = elbow.shape[0]
    lower = np.full((n, 3), np.inf)
    upper = np.full((n, 3), np.inf)
    origin = np.zeros_like(elbow)
    for obstacle in obstacles:
        for k, (a, b) in enumerate(((origin, elbow), (elbow, foretip))):
            lo, hi = segment_distance_bounds(obstacle, a, b)
            np.minimum(lower[:, k], lo, out=lower[:, k])
            np.minimum(upper[:, k], hi, out=upper[:, k])
        lo, hi = point_distance(obstacle, foretip)
        np.minimum(lower[:, 2], lo, out=lower[:, 2])
        np.minimum(upper[:, 2], hi, out=upper[:, 2])
    r = radii_mm(model)
    return lower - r, upper - r


def clearance_mm(
    q_deg: npt.ArrayLike, obstacles: Sequence[Obstacle], model: RobotModel = DEFAULT_MODEL
) -> FloatArray:
    """Smallest gap between the robot model's surface and any obstacle, in mm.

    Never over-estimated (see the module docstring); <= 0 means contact, negative
    values are penetration depths.  No obstacles: +inf.

    Args:
        q_deg: configurations. Shape (n, 3) or (3,).
        obstacles: obstacle models.
        model: the robot's radii (margin included).

    Returns:
        Shape (n,).
    """
    elbow, foretip = elbow_and_foretip(q_deg)
    lower, _ = part_clearance_bounds(elbow, foretip, obstacles, model)
    return np.asarray(lower.min(axis=1))


def in_collision(
    q_deg: npt.ArrayLike, obstacles: Sequence[Obstacle], model: RobotModel = DEFAULT_MODEL
) -> BoolArray:
    """Whether the robot model touches any obstacle at each configuration. Shape (n,)."""
    return np.asarray(clearance_mm(q_deg, obstacles, model) <= 0.0)


def bench_clearance_mm(
    q_deg: npt.ArrayLike, model: RobotModel = DEFAULT_MODEL, bench_z_mm: float = BENCH_Z_MM
) -> FloatArray:
    """Height of the robot model's lowest surface point above the bench top (exact). Shape (n,)."""
    return clearance_mm(q_deg, [HalfSpace(bench_z_mm)], model)
