"""The compiled core of the exact transform (numba): per-box certificates and the box search.

`cell.cspace` documents the method; this module is its inner loop, written per box in
scalar code and compiled by numba, because the vectorised numpy version it replaces
spent most of its time in array-call overhead (≈ 300 numpy calls per refinement level,
four levels at 5°: 6–9 ms per obstacle; this kernel: 1–2 ms).  Each root box of units is
searched depth first: a box is CLEAR (every part of the arm certified clear by a
supporting half-space of the obstacle), BLOCKED (a configuration touches; for a box of
several units, every node touches) or split.

An obstacle reaches the kernel as one flat float array (`encode`): its kind, its
numbers and, for a polyhedron, its vertices, face planes and edges.  One array, and
tuples for everything else, because each array passed to a compiled function costs
atomic reference counting (≈ 50 ns per call with five arrays: most of the run time).
The signed distance, its gradient (the normal of a supporting half-space, tight at the
point) and the support function of each shape are closed forms; a polyhedron's gradient
is numerical.

Compiled on first use and cached on disk beside this file (numba's ``cache=True``), so
only the first process on a machine pays the compilation (≈ 15 s here); later ones load
it in well under a second.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Polyhedron, Sphere
from cell.robot import FOREARM_MM, UPPER_ARM_MM

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Vec3 = tuple[float, float, float]

SPHERE, BOX, CYLINDER, POLYHEDRON, HALF_SPACE = 0, 1, 2, 3, 4

CLOSEST_ITERATIONS = 6
"""False-position steps towards a link's point nearest the obstacle (any point gives a
valid half-space; a nearer one a tighter bound)."""

MAX_REFINE_DEPTH = 16
"""A cap on the splits inside one unit (the refine stop is reached first)."""

# the flat obstacle array: [kind, vertices V, faces F, edges E, 16 numbers, V×3 vertices,
# F×4 face planes (n·x + d <= 0 inside), E×3 edge starts, E×3 edge vectors]
_P = 4
_V = _P + 16

_TINY = 1e-12
_GRADIENT_STEP_MM = 1e-3
_STACK = 4096
"""Depth-first stack of boxes: at most 8 per level, and fewer than 30 levels."""

_jit = numba.njit(cache=True, nogil=True)
_inline = numba.njit(cache=True, nogil=True, inline="always")
"""For the small per-point functions: inlined into the box classification."""


def encode(obstacle: Obstacle) -> FloatArray:
    """The kernel's flat array for a convex obstacle (a `Slice`: encode its convex pieces).

    Numbers: sphere: centre, radius; box: centre, rotation box→world row-major,
    half-sizes; cylinder: centre of the solid, axis index, radius, half-length;
    half-space: z; polyhedron: none (its arrays follow).
    """
    tail: list[FloatArray] = []
    counts = (0, 0, 0)
    if isinstance(obstacle, Sphere):
        kind, numbers = SPHERE, np.array([*obstacle.centre_mm, obstacle.radius_mm])
    elif isinstance(obstacle, Box):
        centre, rot, half = obstacle._frame
        kind, numbers = BOX, np.concatenate([centre, rot.ravel(), half])
    elif isinstance(obstacle, Cylinder):
        centre, k, r, half_len = obstacle._frame
        kind, numbers = CYLINDER, np.array([*centre, float(k), r, half_len])
    elif isinstance(obstacle, HalfSpace):
        kind, numbers = HALF_SPACE, np.array([obstacle.z_mm])
    elif isinstance(obstacle, Polyhedron):
        normals, offsets = obstacle._planes
        starts, vectors = obstacle._edges
        vertices = np.asarray(obstacle.vertices_mm, dtype=np.float64)
        kind, numbers = POLYHEDRON, np.zeros(0)
        counts = (vertices.shape[0], normals.shape[0], starts.shape[0])
        tail = [vertices.ravel(), np.column_stack([normals, offsets]).ravel()]
        tail += [np.asarray(starts, np.float64).ravel(), np.asarray(vectors, np.float64).ravel()]
    else:
        raise TypeError(f"the kernel takes convex obstacles, not {type(obstacle).__name__}")
    head = np.zeros(_V)
    head[:_P] = kind, *counts
    head[_P : _P + numbers.size] = numbers
    return np.ascontiguousarray(np.concatenate([head, *tail]))


# ------------------------------------------------------------------ geometry of one point


@_inline
def _unit(x: float, y: float, z: float) -> Vec3:
    """Normalise; a zero vector becomes +Z (any direction gives a valid half-space)."""
    norm = math.sqrt(x * x + y * y + z * z)
    if norm < _TINY:
        return 0.0, 0.0, 1.0
    return x / norm, y / norm, z / norm


@_inline
def _cross_section(k: int, dx: float, dy: float, dz: float) -> Vec3:
    """(i, j, along) components of a vector for a cylinder with its axis along `k`."""
    if k == 0:
        return dy, dz, dx
    if k == 1:
        return dx, dz, dy
    return dx, dy, dz


@_jit
def _polyhedron_sd(geom: FloatArray, x: float, y: float, z: float) -> float:
    """Exact signed distance to a convex polyhedron (as `Polyhedron.signed_distance`)."""
    n_v, n_f, n_e = int(geom[1]), int(geom[2]), int(geom[3])
    f0 = _V + 3 * n_v
    s0 = f0 + 4 * n_f
    e0 = s0 + 3 * n_e
    inside, best, largest_offset = -math.inf, 0, 0.0
    for f in range(n_f):
        o = f0 + 4 * f
        value = geom[o] * x + geom[o + 1] * y + geom[o + 2] * z + geom[o + 3]
        if value > inside:
            inside, best = value, o
        largest_offset = max(largest_offset, abs(geom[o + 3]))
    if inside <= 0.0:
        return inside
    # a nearest point inside a face belongs to the face of the largest plane distance
    fx = x - inside * geom[best]
    fy = y - inside * geom[best + 1]
    fz = z - inside * geom[best + 2]
    slack = 1e-9 * (1.0 + largest_offset)
    on_face = True
    for f in range(n_f):
        o = f0 + 4 * f
        if geom[o] * fx + geom[o + 1] * fy + geom[o + 2] * fz + geom[o + 3] > slack:
            on_face = False
            break
    if on_face:
        return inside
    edge = math.inf
    for e in range(n_e):
        s, v = s0 + 3 * e, e0 + 3 * e
        rx, ry, rz = x - geom[s], y - geom[s + 1], z - geom[s + 2]
        vx, vy, vz = geom[v], geom[v + 1], geom[v + 2]
        t = min(max((rx * vx + ry * vy + rz * vz) / (vx * vx + vy * vy + vz * vz), 0.0), 1.0)
        dx, dy, dz = rx - t * vx, ry - t * vy, rz - t * vz
        edge = min(edge, math.sqrt(dx * dx + dy * dy + dz * dz))
    return edge


@_inline
def signed_distance(geom: FloatArray, x: float, y: float, z: float) -> float:
    """Signed distance from (x, y, z) to the obstacle, negative inside."""
    kind, p = int(geom[0]), _P
    if kind == SPHERE:
        dx, dy, dz = x - geom[p], y - geom[p + 1], z - geom[p + 2]
        return float(math.sqrt(dx * dx + dy * dy + dz * dz) - geom[p + 3])
    if kind == BOX:
        dx, dy, dz = x - geom[p], y - geom[p + 1], z - geom[p + 2]
        outside, deepest = 0.0, -math.inf
        for k in range(3):
            local = dx * geom[p + 3 + k] + dy * geom[p + 6 + k] + dz * geom[p + 9 + k]
            q = abs(local) - geom[p + 12 + k]
            outside += max(q, 0.0) ** 2
            deepest = max(deepest, q)
        return math.sqrt(outside) + min(deepest, 0.0)
    if kind == CYLINDER:
        di, dj, along = _cross_section(
            int(geom[p + 3]), x - geom[p], y - geom[p + 1], z - geom[p + 2]
        )
        qu, qv = math.sqrt(di * di + dj * dj) - geom[p + 4], abs(along) - geom[p + 5]
        ou, ov = max(qu, 0.0), max(qv, 0.0)
        return float(math.sqrt(ou * ou + ov * ov) + min(max(qu, qv), 0.0))
    if kind == HALF_SPACE:
        return float(z - geom[p])
    return _polyhedron_sd(geom, x, y, z)


@_inline
def gradient(geom: FloatArray, x: float, y: float, z: float) -> Vec3:
    """The gradient of the signed distance at (x, y, z), a unit vector (at a kink, one of
    its subgradients): the normal of the supporting half-space tight at the point."""
    kind, p = int(geom[0]), _P
    if kind == SPHERE:
        return _unit(x - geom[p], y - geom[p + 1], z - geom[p + 2])
    if kind == BOX:
        dx, dy, dz = x - geom[p], y - geom[p + 1], z - geom[p + 2]
        l0 = dx * geom[p + 3] + dy * geom[p + 6] + dz * geom[p + 9]
        l1 = dx * geom[p + 4] + dy * geom[p + 7] + dz * geom[p + 10]
        l2 = dx * geom[p + 5] + dy * geom[p + 8] + dz * geom[p + 11]
        q0, q1, q2 = abs(l0) - geom[p + 12], abs(l1) - geom[p + 13], abs(l2) - geom[p + 14]
        s0 = -1.0 if l0 < 0.0 else 1.0
        s1 = -1.0 if l1 < 0.0 else 1.0
        s2 = -1.0 if l2 < 0.0 else 1.0
        if max(q0, q1, q2) > 0.0:
            m0, m1, m2 = max(q0, 0.0) * s0, max(q1, 0.0) * s1, max(q2, 0.0) * s2
        elif q0 >= q1 and q0 >= q2:  # inside: the nearest face (the first of equals)
            m0, m1, m2 = s0, 0.0, 0.0
        elif q1 >= q2:
            m0, m1, m2 = 0.0, s1, 0.0
        else:
            m0, m1, m2 = 0.0, 0.0, s2
        mx, my, mz = _unit(m0, m1, m2)
        return (
            mx * geom[p + 3] + my * geom[p + 4] + mz * geom[p + 5],
            mx * geom[p + 6] + my * geom[p + 7] + mz * geom[p + 8],
            mx * geom[p + 9] + my * geom[p + 10] + mz * geom[p + 11],
        )
    if kind == CYLINDER:
        k = int(geom[p + 3])
        di, dj, da = _cross_section(k, x - geom[p], y - geom[p + 1], z - geom[p + 2])
        rho = math.sqrt(di * di + dj * dj)
        ui, uj = (1.0, 0.0) if rho < _TINY else (di / rho, dj / rho)
        q_r, q_a = rho - geom[p + 4], abs(da) - geom[p + 5]
        sign_a = -1.0 if da < 0.0 else 1.0
        if max(q_r, q_a) > 0.0:
            m_r, m_a = max(q_r, 0.0), max(q_a, 0.0) * sign_a
        else:
            m_r, m_a = (1.0, 0.0) if q_r >= q_a else (0.0, sign_a)
        norm = math.sqrt(m_r * m_r + m_a * m_a)
        ni, nj, na = m_r / norm * ui, m_r / norm * uj, m_a / norm
        if k == 0:
            return na, ni, nj
        if k == 1:
            return ni, na, nj
        return ni, nj, na
    if kind == HALF_SPACE:
        return 0.0, 0.0, 1.0
    h = _GRADIENT_STEP_MM
    return _unit(
        _polyhedron_sd(geom, x + h, y, z) - _polyhedron_sd(geom, x - h, y, z),
        _polyhedron_sd(geom, x, y + h, z) - _polyhedron_sd(geom, x, y - h, z),
        _polyhedron_sd(geom, x, y, z + h) - _polyhedron_sd(geom, x, y, z - h),
    )


@_inline
def support(geom: FloatArray, nx: float, ny: float, nz: float) -> float:
    """max over the obstacle of n·y for a unit direction n (the support function)."""
    kind, p = int(geom[0]), _P
    if kind == HALF_SPACE:
        return float(geom[p])
    if kind == POLYHEDRON:
        best = -math.inf
        for v in range(_V, _V + 3 * int(geom[1]), 3):
            best = max(best, nx * geom[v] + ny * geom[v + 1] + nz * geom[v + 2])
        return best
    out = nx * geom[p] + ny * geom[p + 1] + nz * geom[p + 2]
    if kind == SPHERE:
        return float(out + geom[p + 3])
    if kind == BOX:
        for k in range(3):
            along = nx * geom[p + 3 + k] + ny * geom[p + 6 + k] + nz * geom[p + 9 + k]
            out += geom[p + 12 + k] * abs(along)
        return float(out)
    _, _, along = _cross_section(int(geom[p + 3]), nx, ny, nz)  # a cylinder
    return float(out + geom[p + 5] * abs(along) + geom[p + 4] * math.sqrt(max(1.0 - along**2, 0.0)))


@_jit
def signed_distances(geom: FloatArray, points: FloatArray) -> FloatArray:
    """`signed_distance` at each of `points` (m, 3)."""
    out = np.empty(points.shape[0])
    for r in range(points.shape[0]):
        out[r] = signed_distance(geom, points[r, 0], points[r, 1], points[r, 2])
    return out


@_jit
def support_planes(geom: FloatArray, points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Half-spaces n·y <= b containing the obstacle, tight at each of `points` (m, 3):
    outside, n points from the obstacle's nearest point and n·p − b is the distance.
    Returns (n (m, 3), b (m,))."""
    m = points.shape[0]
    normals, offsets = np.empty((m, 3)), np.empty(m)
    for r in range(m):
        nx, ny, nz = gradient(geom, points[r, 0], points[r, 1], points[r, 2])
        normals[r, 0], normals[r, 1], normals[r, 2] = nx, ny, nz
        offsets[r] = support(geom, nx, ny, nz)
    return normals, offsets


# ------------------------------------------------------------------ the arm over a box


@_inline
def _foretip_reach(t3_rad: float) -> float:
    """Distance origin → fore-tip as a function of the elbow angle (law of cosines)."""
    return math.sqrt(
        UPPER_ARM_MM**2 + FOREARM_MM**2 - 2.0 * UPPER_ARM_MM * FOREARM_MM * math.cos(t3_rad)
    )


@_inline
def _motion(lo: Vec3, hi: Vec3) -> Vec3:
    """Largest displacement from the centre configuration over the joint box [lo, hi]
    (radians): of the elbow as the upper arm's end, of the elbow as the forearm's start,
    and of the fore-tip.

    Joints are undone elbow → shoulder → base, each a rotation of everything beyond
    it; a point at distance R from the axis moves at most 2R·sin(h/2) (h = half-width).
    Along a link the bound is linear between the values at its ends.
    """
    h1, h2, h3 = (hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0, (hi[2] - lo[2]) / 2.0
    sin_half1 = math.sin(h1 / 2.0)
    sin1 = 2.0 * sin_half1 * math.cos(h1 / 2.0)  # sin h1
    vers1 = 2.0 * sin_half1 * sin_half1  # 1 − cos h1
    chord2, chord3 = 2.0 * math.sin(h2 / 2.0), 2.0 * math.sin(h3 / 2.0)
    if lo[1] <= 0.0 <= hi[1]:
        cos_max = 1.0
    else:
        cos_max = max(abs(math.cos(lo[1])), abs(math.cos(hi[1])))
    # the base turn moves a point r_xy from the Z axis by r_xy·sin(h1) across the arm's
    # plane and r_xy·(1 − cos h1) within it; the other joints move it within the plane
    r_xy = UPPER_ARM_MM * cos_max
    elbow_upper = math.hypot(r_xy * sin1, UPPER_ARM_MM * chord2 + r_xy * vers1)
    elbow_fore = math.hypot(UPPER_ARM_MM * sin1, UPPER_ARM_MM * (chord2 + vers1))
    reach = _foretip_reach(hi[2])
    tip = math.hypot(reach * sin1, FOREARM_MM * chord3 + reach * (chord2 + vers1))
    return elbow_upper, elbow_fore, tip


@_jit
def part_motion_mm(lo_deg: FloatArray, hi_deg: FloatArray) -> FloatArray:
    """`_motion` for each row of the boxes [lo, hi] (degrees, (n, 3)). Returns (n, 3)."""
    out = np.empty((lo_deg.shape[0], 3))
    for r in range(lo_deg.shape[0]):
        lo = (math.radians(lo_deg[r, 0]), math.radians(lo_deg[r, 1]), math.radians(lo_deg[r, 2]))
        hi = (math.radians(hi_deg[r, 0]), math.radians(hi_deg[r, 1]), math.radians(hi_deg[r, 2]))
        out[r, 0], out[r, 1], out[r, 2] = _motion(lo, hi)
    return out


@_inline
def _arm(t1: float, t2: float, t3: float) -> tuple[float, float, float, float, float, float]:
    """Forward kinematics (radians; cell/robot.py): the elbow's and the fore-tip's (r, z)
    in the arm's vertical plane, and cos θ1, sin θ1 of that plane."""
    r_e, z_e = UPPER_ARM_MM * math.cos(t2), UPPER_ARM_MM * math.sin(t2)
    fore = t2 + t3 - math.pi
    return (
        r_e,
        z_e,
        r_e + FOREARM_MM * math.cos(fore),
        z_e + FOREARM_MM * math.sin(fore),
        math.cos(t1),
        math.sin(t1),
    )


@_inline
def _slope(geom: FloatArray, a: Vec3, b: Vec3, t: float) -> float:
    """d/dt of the signed distance at a + t·(b − a)."""
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    gx, gy, gz = gradient(geom, a[0] + t * dx, a[1] + t * dy, a[2] + t * dz)
    return gx * dx + gy * dy + gz * dz


@_inline
def _closest_on_link(geom: FloatArray, a: Vec3, b: Vec3) -> float:
    """t in [0, 1] of the link's point nearest the obstacle.

    The signed distance is convex along the link, so its slope ∇sd·(b − a) is
    increasing: its root is bracketed in [0, 1] and found by false position (Illinois).
    Any t gives a valid half-space; an accurate one a tight bound.
    """
    f_lo, f_hi = _slope(geom, a, b, 0.0), _slope(geom, a, b, 1.0)
    if f_lo >= 0.0:
        return 0.0
    if f_hi <= 0.0:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(CLOSEST_ITERATIONS):
        span = f_hi - f_lo  # opposite signs, unless the root was hit exactly
        c = hi - f_hi * (hi - lo) / (span if span != 0.0 else 1.0)
        f_c = _slope(geom, a, b, c)
        if f_c * f_hi > 0.0:  # the root stays on the lo side: halve f_lo (Illinois)
            f_lo = 0.5 * f_lo
        else:
            lo, f_lo = hi, f_hi
        hi, f_hi = c, f_c
    return hi


@_inline
def _plane_slack(h: Vec3, reach: float) -> tuple[float, float]:
    """Taylor remainders of n·P over a box (half-widths h, radians) for the elbow and fore-tip.

    For a fixed unit n, n·P(q) is a trigonometric polynomial whose second derivatives
    are bounded by distances from the joint axes: |∂²/∂θi∂θj| <= the distance of P from
    the later joint's axis (220 mm for the elbow; reach, reach and 160 mm for the
    fore-tip).  So n·P(q) >= n·P(c) + ∇(n·P)(c)·(q − c) − ½ Σ M_ij h_i h_j.
    """
    s12 = (h[0] + h[1]) ** 2
    tip = 0.5 * (reach * s12 + FOREARM_MM * ((h[0] + h[1] + h[2]) ** 2 - s12))
    return 0.5 * UPPER_ARM_MM * s12, tip


@_inline
def _weights(part: int) -> tuple[float, float, float, float]:
    """Weights of the elbow and the fore-tip in a part's two ends (the origin has
    neither): upper arm origin → elbow, forearm elbow → fore-tip, gripper fore-tip."""
    if part == 0:
        return 0.0, 0.0, 1.0, 0.0
    if part == 1:
        return 1.0, 0.0, 0.0, 1.0
    return 0.0, 1.0, 0.0, 1.0


@_inline
def _ends(
    part: int, r_e: float, z_e: float, r_t: float, z_t: float
) -> tuple[float, float, float, float]:
    """A part's two ends (r, z) in the arm's plane from the elbow's and the fore-tip's."""
    ae, at, be, bt = _weights(part)
    return ae * r_e + at * r_t, ae * z_e + at * z_t, be * r_e + bt * r_t, be * z_e + bt * z_t


@_inline
def _end_motions(part: int, g: Vec3) -> tuple[float, float]:
    """The motion bounds of a part's two ends from `_motion`'s three."""
    if part == 0:
        return 0.0, g[0]
    if part == 1:
        return g[1], g[2]
    return g[2], g[2]


@_inline
def _plane_bound(
    r: float,
    z: float,
    tip: float,
    elbow: float,
    motion: float,
    plane: tuple[float, float, float, float],
    elbow_rz: tuple[float, float],
    h: Vec3,
    slack: tuple[float, float],
) -> tuple[float, float, float, float]:
    """Lower bound over the box of n·P − b at a part's end P = (r, z) in the arm's plane
    (tip, elbow: its weights of the fore-tip and the elbow), and the first-order change
    of n·P per joint (whose signs point to the corner where it is least)."""
    nu, nv, nz, off = plane
    d1, d2 = r * nv, r * nz - z * nu
    d3 = tip * ((r - elbow_rz[0]) * nz - (z - elbow_rz[1]) * nu)
    first = abs(d1) * h[0] + abs(d2) * h[1] + abs(d3) * h[2]
    change = min(first + tip * slack[1] + elbow * slack[0], motion)
    return r * nu + z * nz - off - change, d1, d2, d3


@_inline
def _sign(v: float) -> float:
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@_jit
def classify_box(
    geom: FloatArray,
    bounding: tuple[float, float, float, float],
    radii: Vec3,
    lo: Vec3,
    hi: Vec3,
    nodes_lo: Vec3,
    nodes_hi: Vec3,
    known: tuple[bool, bool, bool],
) -> tuple[bool, bool, float, float, tuple[bool, bool, bool]]:
    """Classify one joint box [lo, hi] (radians) against one convex obstacle.

    Each part (upper arm, forearm, gripper; the gripper centre is a segment of length 0)
    not yet proven clear is first tested against the obstacle's enclosing sphere
    (`bounding`: centre, radius; radius < 0 for none) with the motion bound, which
    clears far boxes cheaply.  A near part gets a supporting half-space of the obstacle
    tight at its point nearest the obstacle in the box's centre configuration; the plane
    distance is linear along the part, so its least value over the box is at one of the
    ends, and for each end it is bounded below by its value at the centre minus the
    smaller of the end's motion bound and the first-order change (motion towards the
    plane only) plus the Taylor remainder.  The clearance is also evaluated exactly at
    one point of the part (an attained value) at the centre and at the corner where the
    first-order model is least.

    Args:
        nodes_lo, nodes_hi: the box spanned by the grid nodes inside, for `touching`.
        known: parts proven clear over an enclosing box.

    Returns:
        (clear: no configuration touches; touching: every configuration of the nodes'
        box touches; the least clearance attained at a configuration of the box by a
        part not proven clear (+inf if none; <= 0: a configuration touches); the
        fore-tip's motion bound; the parts proven clear over this box).
    """
    # the gripper sphere inside the forearm capsule (centred on its end) is covered by it
    cleared = int(known[0]) | int(known[1]) << 1 | int(known[2] or radii[2] <= radii[1]) << 2
    q = ((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0)
    h = ((hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0, (hi[2] - lo[2]) / 2.0)
    g = _motion(lo, hi)
    g_nodes = g if nodes_lo == lo and nodes_hi == hi else _motion(nodes_lo, nodes_hi)
    r_e, z_e, r_t, z_t, c1, s1 = _arm(q[0], q[1], q[2])
    least = math.inf
    touching = hit = False
    near = 0  # bit per part: to be certified with a half-space
    for part in range(3):
        if cleared >> part & 1:
            continue
        ra, za, rb, zb = _ends(part, r_e, z_e, r_t, z_t)
        ga, gb = _end_motions(part, g)
        na, nb = _end_motions(part, g_nodes)
        if bounding[3] >= 0.0:  # the part's point nearest the sphere's centre, in-plane
            dr, dz = rb - ra, zb - za
            cu = bounding[0] * c1 + bounding[1] * s1
            cv = bounding[1] * c1 - bounding[0] * s1
            t = ((cu - ra) * dr + (bounding[2] - za) * dz) / max(dr * dr + dz * dz, 1e-300)
            t = min(max(t, 0.0), 1.0)
            pr, pz = ra + t * dr - cu, za + t * dz - bounding[2]
            gap = math.sqrt(pr * pr + pz * pz + cv * cv) - bounding[3] - max(ga, gb)
            if gap - radii[part] > 0.0:
                cleared |= 1 << part
                continue
            # a cheap attained value there: a box it shows touching needs no search
            r0, z0 = ra + t * dr, za + t * dz
            sd0 = signed_distance(geom, r0 * c1, r0 * s1, z0) - radii[part]
            least = min(least, sd0)
            hit |= sd0 <= 0.0
            touching |= sd0 + na + t * (nb - na) <= 0.0
        near |= 1 << part
    if not hit:
        slack = _plane_slack(h, _foretip_reach(q[2] + h[2]))
        for part in range(3):
            if not near >> part & 1:
                continue
            ae, at, be, bt = _weights(part)
            ra, za, rb, zb = _ends(part, r_e, z_e, r_t, z_t)
            ga, gb = _end_motions(part, g)
            na, nb = _end_motions(part, g_nodes)
            a = (ra * c1, ra * s1, za)
            b = (rb * c1, rb * s1, zb)
            if int(geom[0]) == HALF_SPACE:  # linear: the lower end is nearest
                t = 1.0 if zb < za else 0.0
            else:
                t = _closest_on_link(geom, a, b)
            x = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2]))
            nx, ny, nz = gradient(geom, x[0], x[1], x[2])
            # n along the arm's plane, across it, vertical; and the plane's offset
            plane = (nx * c1 + ny * s1, ny * c1 - nx * s1, nz, support(geom, nx, ny, nz))
            low_a, a1, a2, a3 = _plane_bound(ra, za, at, ae, ga, plane, (r_e, z_e), h, slack)
            low_b, b1, b2, b3 = _plane_bound(rb, zb, bt, be, gb, plane, (r_e, z_e), h, slack)
            if min(low_a, low_b) - radii[part] > 0.0:
                cleared |= 1 << part
            upper = signed_distance(geom, x[0], x[1], x[2]) - radii[part]
            touching |= upper + na + t * (nb - na) <= 0.0
            # the corner where the first-order model of the nearer end is least
            d1, d2, d3 = (a1, a2, a3) if low_a < low_b else (b1, b2, b3)
            re_w, ze_w, rt_w, zt_w, c_w, s_w = _arm(
                q[0] - _sign(d1) * h[0], q[1] - _sign(d2) * h[1], q[2] - _sign(d3) * h[2]
            )
            r_w = (1.0 - t) * (ae * re_w + at * rt_w) + t * (be * re_w + bt * rt_w)
            z_w = (1.0 - t) * (ae * ze_w + at * zt_w) + t * (be * ze_w + bt * zt_w)
            corner = signed_distance(geom, r_w * c_w, r_w * s_w, z_w) - radii[part]
            least = min(least, upper, corner)
    proven = (cleared & 1 == 1, cleared & 2 == 2, cleared & 4 == 4)
    clear = cleared == 7
    return clear, touching and not clear, math.inf if clear else least, g[2], proven


# ------------------------------------------------------------------ the search


@_jit
def transform(
    geom: FloatArray,
    bounding: FloatArray,
    radii: FloatArray,
    edges: FloatArray,
    roots_a: IntArray,
    roots_b: IntArray,
    refine_stop_mm: float,
    blocked: BoolArray,
) -> tuple[int, int]:
    """Mark in `blocked` every unit in the root boxes where the arm can meet the obstacle.

    Each root box [roots_a, roots_b) of units is searched depth first; `edges[k, i]` is
    the lower edge of unit i of joint k in degrees (rows padded to a common length).
    A box of several units is BLOCKED whole when a point of the arm stays inside the
    obstacle at every node of it, else split at its middle units; a single unit is
    BLOCKED at an attained contact, else halved along every joint whose motion is at
    least half the largest, until one of its configurations comes within
    `refine_stop_mm` of the obstacle (or its fore-tip cannot move more than that, or
    `MAX_REFINE_DEPTH`): a unit still undecided then is BLOCKED.

    Returns:
        (boxes evaluated, units BLOCKED undecided).
    """
    sphere = (bounding[0], bounding[1], bounding[2], bounding[3])
    r3 = (radii[0], radii[1], radii[2])
    step = edges[1, 2] - edges[1, 1]  # an unclipped unit
    # the stack: unit index ranges [a, b), corners in degrees, depth, parts known clear
    st_a = np.empty((_STACK, 3), dtype=np.int64)
    st_b = np.empty((_STACK, 3), dtype=np.int64)
    st_lo = np.empty((_STACK, 3))
    st_hi = np.empty((_STACK, 3))
    st_depth = np.empty(_STACK, dtype=np.int64)
    st_known = np.empty((_STACK, 3), dtype=np.bool_)
    evaluated = undecided = 0
    for root in range(roots_a.shape[0]):
        for k in range(3):
            st_a[0, k], st_b[0, k] = roots_a[root, k], roots_b[root, k]
            st_lo[0, k], st_hi[0, k] = edges[k, roots_a[root, k]], edges[k, roots_b[root, k]]
            st_known[0, k] = False
        st_depth[0] = 0
        top = 1
        while top:
            top -= 1
            a = (st_a[top, 0], st_a[top, 1], st_a[top, 2])
            b = (st_b[top, 0], st_b[top, 1], st_b[top, 2])
            depth = st_depth[top]
            single = b[0] - a[0] == 1 and b[1] - a[1] == 1 and b[2] - a[2] == 1
            if single and blocked[a[0], a[1], a[2]]:
                continue  # a sub-box of a unit already BLOCKED
            lo_deg = (st_lo[top, 0], st_lo[top, 1], st_lo[top, 2])
            hi_deg = (st_hi[top, 0], st_hi[top, 1], st_hi[top, 2])
            lo = (math.radians(lo_deg[0]), math.radians(lo_deg[1]), math.radians(lo_deg[2]))
            hi = (math.radians(hi_deg[0]), math.radians(hi_deg[1]), math.radians(hi_deg[2]))
            known = (st_known[top, 0], st_known[top, 1], st_known[top, 2])
            nodes_lo, nodes_hi = lo, hi
            if not single:
                nodes_lo = (
                    math.radians(edges[0, 0] + step * a[0]),
                    math.radians(edges[1, 0] + step * a[1]),
                    math.radians(edges[2, 0] + step * a[2]),
                )
                nodes_hi = (
                    math.radians(edges[0, 0] + step * (b[0] - 1)),
                    math.radians(edges[1, 0] + step * (b[1] - 1)),
                    math.radians(edges[2, 0] + step * (b[2] - 1)),
                )
            evaluated += 1
            clear, touching, least, tip_motion, proven = classify_box(
                geom, sphere, r3, lo, hi, nodes_lo, nodes_hi, known
            )
            if clear:
                continue
            if single:
                settled = (
                    depth >= MAX_REFINE_DEPTH
                    or least <= refine_stop_mm
                    or tip_motion <= refine_stop_mm
                )
                if least <= 0.0 or settled:
                    undecided += least > 0.0
                    blocked[a[0], a[1], a[2]] = True
                    continue
            elif touching:
                blocked[a[0] : b[0], a[1] : b[1], a[2] : b[2]] = True
                continue
            if top + 8 > _STACK:
                raise RuntimeError("cell.kernel.transform: box stack overflow")
            # a unit: halve every joint whose motion is at least half the largest one's
            reach = _foretip_reach(hi[2])
            weight = (
                (hi_deg[0] - lo_deg[0]) * reach,
                (hi_deg[1] - lo_deg[1]) * reach,
                (hi_deg[2] - lo_deg[2]) * FOREARM_MM,
            )
            big = 0.5 * max(weight[0], weight[1], weight[2])
            for split in range(8):
                upper = (split >> 2 & 1 == 1, split >> 1 & 1 == 1, split & 1 == 1)
                empty = False
                for k in range(3):
                    st_known[top, k] = proven[k]
                    if single:
                        halve = weight[k] >= big
                        empty |= upper[k] and not halve
                        mid = (lo_deg[k] + hi_deg[k]) / 2.0
                        st_a[top, k], st_b[top, k] = a[k], b[k]
                        st_lo[top, k] = mid if halve and upper[k] else lo_deg[k]
                        st_hi[top, k] = mid if halve and not upper[k] else hi_deg[k]
                    else:  # several units: split at the middle units
                        mid_k = (a[k] + b[k]) // 2 if b[k] - a[k] > 1 else b[k]
                        lo_k, hi_k = (mid_k, b[k]) if upper[k] else (a[k], mid_k)
                        empty |= lo_k >= hi_k
                        st_a[top, k], st_b[top, k] = lo_k, hi_k
                        st_lo[top, k], st_hi[top, k] = edges[k, lo_k], edges[k, hi_k]
                if not empty:
                    st_depth[top] = depth + 1 if single else 0
                    top += 1
    return evaluated, undecided
