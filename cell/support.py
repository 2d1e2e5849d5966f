"""Supporting half-spaces of the convex obstacles: the certificates of the exact transform.

A half-space {y : n·y <= b} (|n| = 1) that contains an obstacle proves every point
x with n·x − b > ρ to be more than ρ from it, for *any* choice of n.  The choice
only decides how tight the proof is: n along the direction from the obstacle's
nearest point to x (the gradient of the signed distance) makes n·x − b equal the
distance at x, and for a link, the pair of nearest points makes it the link's
distance (convex duality).  Because n·x is linear in x, a plane bound over a
moving link needs only its two end points (`cell.cspace`).

Closed forms for the sphere, box, cylinder and half-space; a convex polyhedron uses
the numerical gradient of its exact signed distance and its vertices' support.
Components are separate (n,) arrays: numpy reductions over a length-3 axis are slow.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Polyhedron, Sphere

FloatArray = npt.NDArray[np.float64]
Vec = tuple[FloatArray, FloatArray, FloatArray]

_TINY = 1e-12
_GRADIENT_STEP_MM = 1e-3


def support_mm(obstacle: Obstacle, n: Vec) -> FloatArray:
    """max over the obstacle of n·y for unit directions n (the support function). Shape (m,)."""
    nx, ny, nz = n
    if isinstance(obstacle, Sphere):
        cx, cy, cz = obstacle.centre_mm
        return np.asarray(nx * cx + ny * cy + nz * cz + obstacle.radius_mm)
    if isinstance(obstacle, Box):
        centre, rot, half = obstacle._frame
        out: FloatArray = nx * centre[0] + ny * centre[1] + nz * centre[2]
        for k in range(3):
            out = out + half[k] * np.abs(nx * rot[0, k] + ny * rot[1, k] + nz * rot[2, k])
        return np.asarray(out)
    if isinstance(obstacle, Cylinder):
        centre, k, r, half_len = obstacle._frame
        along = n[k]
        return np.asarray(
            nx * centre[0]
            + ny * centre[1]
            + nz * centre[2]
            + half_len * np.abs(along)
            + r * np.sqrt(np.maximum(1.0 - along * along, 0.0))
        )
    if isinstance(obstacle, Polyhedron):
        v = np.asarray(obstacle.vertices_mm)
        return np.asarray(
            np.max(nx[:, None] * v[:, 0] + ny[:, None] * v[:, 1] + nz[:, None] * v[:, 2], axis=1)
        )
    raise TypeError(f"no support function for {type(obstacle).__name__}")


def _unit(vx: FloatArray, vy: FloatArray, vz: FloatArray) -> Vec:
    """Normalise; a zero vector becomes +Z (any direction gives a valid half-space)."""
    norm = np.sqrt(vx * vx + vy * vy + vz * vz)
    zero = norm < _TINY
    inv = 1.0 / np.where(zero, 1.0, norm)
    return vx * inv, vy * inv, np.where(zero, 1.0, vz * inv)


def support_plane(obstacle: Obstacle, p: Vec) -> tuple[Vec, FloatArray]:
    """A half-space n·y <= b containing the obstacle, tight at the points p.

    Outside the obstacle n points from the nearest point of the obstacle to p and
    n·p − b is the distance; inside, n is the normal of the nearest face.

    Args:
        obstacle: a convex obstacle (not a `Slice`: use its convex pieces).
        p: points, as three (m,) arrays.

    Returns:
        (n as three (m,) arrays, b (m,)).
    """
    if isinstance(obstacle, HalfSpace):
        one = np.ones_like(p[0])
        return (0.0 * one, 0.0 * one, one), np.full(one.shape, obstacle.z_mm)
    n = gradient(obstacle, p)
    return n, support_mm(obstacle, n)


def gradient(obstacle: Obstacle, p: Vec) -> Vec:
    """The gradient of the signed distance at the points p (a unit vector; at a kink
    of the signed distance, one of its subgradients). Not for the half-space or a Slice."""
    x, y, z = p
    if isinstance(obstacle, Sphere):
        cx, cy, cz = obstacle.centre_mm
        n = _unit(x - cx, y - cy, z - cz)
    elif isinstance(obstacle, Box):
        centre, rot, half = obstacle._frame
        dx, dy, dz = x - centre[0], y - centre[1], z - centre[2]
        local = [dx * rot[0, k] + dy * rot[1, k] + dz * rot[2, k] for k in range(3)]
        q = [np.abs(local[k]) - half[k] for k in range(3)]
        sign = [np.where(local[k] < 0.0, -1.0, 1.0) for k in range(3)]
        outside = np.maximum(np.maximum(q[0], q[1]), q[2]) > 0.0
        deepest = np.argmax(np.stack(q), axis=0)  # inside: the nearest face
        m = [
            np.where(outside, np.maximum(q[k], 0.0), (deepest == k).astype(np.float64)) * sign[k]
            for k in range(3)
        ]
        ml = _unit(m[0], m[1], m[2])
        n = (
            ml[0] * rot[0, 0] + ml[1] * rot[0, 1] + ml[2] * rot[0, 2],
            ml[0] * rot[1, 0] + ml[1] * rot[1, 1] + ml[2] * rot[1, 2],
            ml[0] * rot[2, 0] + ml[1] * rot[2, 1] + ml[2] * rot[2, 2],
        )
    elif isinstance(obstacle, Cylinder):
        centre, k, r, half_len = obstacle._frame
        i, j = [m for m in range(3) if m != k]
        d = (x - centre[0], y - centre[1], z - centre[2])
        di, dj, da = d[i], d[j], d[k]
        rho = np.sqrt(di * di + dj * dj)
        flat = rho < _TINY
        inv = 1.0 / np.where(flat, 1.0, rho)
        ui, uj = np.where(flat, 1.0, di * inv), dj * inv
        q_r, q_a = rho - r, np.abs(da) - half_len
        sign_a = np.where(da < 0.0, -1.0, 1.0)
        outside = np.maximum(q_r, q_a) > 0.0
        m_r = np.where(outside, np.maximum(q_r, 0.0), (q_r >= q_a).astype(np.float64))
        m_a = np.where(outside, np.maximum(q_a, 0.0), (q_r < q_a).astype(np.float64)) * sign_a
        norm = np.sqrt(m_r * m_r + m_a * m_a)
        m_r, m_a = m_r / norm, m_a / norm
        comp: list[FloatArray] = [np.zeros_like(x)] * 3
        comp[i], comp[j], comp[k] = m_r * ui, m_r * uj, m_a
        n = (comp[0], comp[1], comp[2])
    elif isinstance(obstacle, Polyhedron):
        pts = np.stack([x, y, z], axis=-1)
        grad = []
        for k in range(3):
            step = np.zeros(3)
            step[k] = _GRADIENT_STEP_MM
            grad.append(obstacle.signed_distance(pts + step) - obstacle.signed_distance(pts - step))
        n = _unit(grad[0], grad[1], grad[2])
    else:
        raise TypeError(f"no gradient for {type(obstacle).__name__}")
    return n
