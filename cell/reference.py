"""A brute-force reference for the C-space transform, for tests and benchmarks.

Independent of `cell.collision` and `cell.cspace`: the robot is 33 points along its
links (plus the gripper sphere at the fore-tip) and a unit is BLOCKED when one of
``per_axis³`` configurations sampled on a lattice through the unit (corners
included) touches an obstacle.  Sampling can only miss contacts, so this is a
lower estimate of the true BLOCKED set: a unit BLOCKED here but CLEAR in the exact
transform is a false CLEAR.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from cell.grid import JointGrid
from cell.obstacles import Obstacle
from cell.robot import DEFAULT_MODEL, FOREARM_MM, REACH_MM, RobotModel, link_points

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]

POINTS_PER_LINK = 16
"""Points per link: between two of them a contact can hide up to half their spacing deep."""


def sampled_clearance_mm(
    q_deg: FloatArray,
    obstacles: Sequence[Obstacle],
    model: RobotModel,
    per_link: int = POINTS_PER_LINK,
) -> FloatArray:
    """Clearance of configurations (n, 3) from points along the links. Shape (n,)."""
    pts = link_points(q_deg, per_link=per_link)  # origin .. elbow .. fore-tip
    # The elbow ends both capsules: it carries the larger radius (the upper arm's end cap).
    elbow_mm = max(model.upper_arm_radius_mm, model.forearm_radius_mm)
    radii = np.array(
        [model.upper_arm_radius_mm] * per_link + [elbow_mm] + [model.forearm_radius_mm] * per_link
    )
    out = np.full(pts.shape[0], np.inf)
    for o in obstacles:
        sd = o.signed_distance(pts)
        out = np.minimum(out, (sd - radii).min(axis=1))
        out = np.minimum(out, sd[:, -1] - model.gripper_radius_mm)
    return out


def sampled_blocked_units(
    obstacles: Sequence[Obstacle],
    grid: JointGrid,
    model: RobotModel = DEFAULT_MODEL,
    per_axis: int = 5,
    per_link: int = POINTS_PER_LINK,
) -> BoolArray:
    """Units where a sampled configuration touches (see the module docstring).

    Only units whose node clearance is within the largest possible motion in a unit
    (half a step at (2·reach + forearm) mm per radian) plus 5 mm are sampled.
    """
    idx = np.indices(grid.shape).reshape(3, -1).T
    motion_mm = np.radians(grid.step_deg / 2.0) * (2.0 * REACH_MM + FOREARM_MM)
    clearance = sampled_clearance_mm(grid.angles(idx), obstacles, model, per_link)
    near = np.flatnonzero(clearance <= motion_mm + 5.0)
    lo, hi = grid.unit_bounds(idx[near])
    s = np.linspace(0.0, 1.0, per_axis)
    frac = np.stack(np.meshgrid(s, s, s, indexing="ij"), axis=-1).reshape(-1, 3)
    blocked = np.zeros(grid.size, dtype=np.bool_)
    chunk = max(1, 3_000_000 // (frac.shape[0] * (2 * per_link + 1)))
    for i in range(0, near.size, chunk):
        sl = slice(i, i + chunk)
        q = lo[sl, None, :] + frac[None] * (hi[sl] - lo[sl])[:, None, :]
        c = sampled_clearance_mm(q.reshape(-1, 3), obstacles, model, per_link).reshape(
            q.shape[0], -1
        )
        blocked[near[sl]] = (c <= 0.0).any(axis=1)
    return blocked.reshape(grid.shape)


def rotation_z_to(v: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """A rotation matrix taking +Z onto the direction `v` (Rodrigues).

    Reference libraries (python-fcl) place capsules and cylinders along their local Z;
    the cross-checks in tests and benchmarks orient them with this.
    """
    z = np.array([0.0, 0.0, 1.0])
    u = np.asarray(v, dtype=np.float64)
    u = u / np.linalg.norm(u)
    axis = np.cross(z, u)
    s, c = float(np.linalg.norm(axis)), float(z @ u)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot: npt.NDArray[np.float64] = np.eye(3) + s * kx + (1 - c) * kx @ kx
    return rot
