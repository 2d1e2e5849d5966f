"""The transform of obstacles into BLOCKED units of joint space (§4.5–4.8).

A unit (node ± step/2, clipped to the limits; cell/grid.py) is BLOCKED if the robot
model meets an obstacle at *any* configuration inside it (§4.5).  Three methods:

``exact`` (default) — conservative and gap-free.  Joint space is cut into boxes of
units, coarse first (`ROOT_DEG`).  For a box with centre c and half-widths h, each
part of the robot (upper-arm capsule, forearm capsule, gripper sphere) is certified
clear of the convex obstacle by a supporting half-space {n·y <= b} of the obstacle
(cell/support.py): n·x − b is linear along a link, so its least value over the box is
at one of the link's two ends, and for each end it is bounded below by its value at c
minus the smaller of (i) `part_motion_mm` (how far the end can move in the box: each
joint turns the points beyond it about its axis) and (ii) the first-order change
Σ|∂(n·P)/∂θi|·hi plus a Taylor remainder (`_plane_slack_mm`).  The plane is taken
at the part's point nearest the obstacle in configuration c (false position on the
slope of the signed distance along the link), where it is tight; any plane is
valid, so the search's accuracy only affects speed.  Far boxes are cleared first
against the obstacle's enclosing sphere with the motion bound alone.  If the bound
exceeds the part's radius for every part the whole box is CLEAR.  The clearance is
also evaluated exactly at one point of each part (an attained value) in the centre
configuration and at the corner where the first-order model is least; if it is <= 0 a
unit is BLOCKED; a box of several units is
BLOCKED as a whole if a point stays inside the obstacle at every node of the box.
Otherwise the box is split: a box of several units at its middle units, a single unit
into halves along every joint whose motion is at least half the largest, until one of
its configurations comes within `REFINE_STOP_MM` of the obstacle (or no point can move
more than that in a sub-box); a unit still undecided then is BLOCKED.  So no unit is
CLEAR in which the robot can touch the obstacle, and an over-blocked unit has a
configuration within about `REFINE_STOP_MM` of it.  Work is restricted to the base
angles whose vertical arm plane comes within the robot's radius of the obstacle; the
bench half-space is the same for every base angle, so one (θ2, θ3) plane is computed
and copied; a `Slice` (not convex) is transformed as the union of its convex pieces.

``slices`` — the dissertation's similar 2-D slices (§4.4, §4.7): the obstacle is
replaced by the rectangle [Dmin, Dmax] × [bench, top] of its footprint's bounding
box in the arm's plane (and its mirror image behind the base axis, for the arm
reaching backwards); one (θ2, θ3) slice is computed (with the exact method) and
copied to every θ1 unit whose plane comes within the robot's radius of the
footprint's angular range.  Conservative, much coarser.

``spheres`` — the §4.6 model: each obstacle is replaced by its enclosing sphere,
transformed with the exact method.  Conservative, coarser still for long objects.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

from cell.collision import radii_mm
from cell.grid import DEFAULT_GRID, JointGrid
from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Polyhedron, Slice, Sphere
from cell.robot import (
    BENCH_Z_MM,
    DEFAULT_MODEL,
    FOREARM_MM,
    UPPER_ARM_MM,
    RobotModel,
)
from cell.support import Vec, gradient, support_plane

log = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

Method = Literal["exact", "slices", "spheres"]
METHODS: tuple[str, ...] = ("exact", "slices", "spheres")

REFINE_STOP_MM = 2.0
"""Splitting inside a unit stops when one of the sub-box's configurations comes within
this of the obstacle (or no point of the arm can move more than this within it); a unit
still undecided then is BLOCKED.  So the over-blocked shell is about this thick in the
workspace, whatever the grid step."""

MAX_REFINE_DEPTH = 16
"""A cap on the splits inside one unit (REFINE_STOP_MM is reached first)."""

CLOSEST_ITERATIONS = 6
"""Alternating projections towards a link's point nearest the obstacle (any point gives
a valid half-space; a nearer one a tighter bound)."""

ROOT_DEG = 8.0
"""Edge of the first boxes, in degrees (rounded to whole units, at least one)."""

_SPLITS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)


def _unit_edges(grid: JointGrid) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unit boundaries per joint in degrees (n_k + 1 values, clipped to the limits)."""
    edges = []
    for k in range(3):
        e = grid.lower_deg[k] + grid.step_deg * (np.arange(grid.shape[k] + 1) - 0.5)
        edges.append(np.clip(e, grid.lower_deg[k], grid.upper_deg[k]))
    return edges[0], edges[1], edges[2]


def _foretip_reach_mm(t3_deg: FloatArray) -> FloatArray:
    """Distance origin → fore-tip as a function of the elbow angle (law of cosines)."""
    c = np.cos(np.radians(t3_deg))
    return np.asarray(
        np.sqrt(UPPER_ARM_MM**2 + FOREARM_MM**2 - 2.0 * UPPER_ARM_MM * FOREARM_MM * c)
    )


def part_motion_mm(lo_deg: FloatArray, hi_deg: FloatArray) -> FloatArray:
    """Largest displacement of points of the robot over the joint boxes [lo, hi], from the centre.

    Joints are undone elbow → shoulder → base, each a rotation of everything beyond
    it; a point at distance R from the axis moves at most 2R·sin(h/2) (h = half-width).
    Along a link the bound is linear between the values at its ends (the distance of
    a forearm point from the origin is at most the chord of the elbow and fore-tip
    distances), which `cell.collision.moving_segment_bounds` exploits.

    Args:
        lo_deg: lower corners. Shape (n, 3).
        hi_deg: upper corners. Shape (n, 3).

    Returns:
        Shape (n, 3): at the elbow as the end of the upper arm (the upper arm's start,
        the origin, does not move), at the elbow as the start of the forearm, and at
        the fore-tip (the forearm's end and the gripper centre).
    """
    half = np.radians(hi_deg - lo_deg) / 2.0
    chord = 2.0 * np.sin(half / 2.0)
    sin1, vers1 = np.sin(half[:, 0]), 1.0 - np.cos(half[:, 0])
    t2_lo, t2_hi = np.radians(lo_deg[:, 1]), np.radians(hi_deg[:, 1])
    spans_zero = (t2_lo <= 0.0) & (t2_hi >= 0.0)
    cos_max = np.where(spans_zero, 1.0, np.maximum(np.abs(np.cos(t2_lo)), np.abs(np.cos(t2_hi))))

    def combined(in_plane: FloatArray, r_xy: FloatArray) -> FloatArray:
        # the base turn moves a point r_xy from the Z axis by r_xy·sin(h1) across the arm's
        # plane and r_xy·(1 − cos h1) within it; the other joints move it within the plane
        return np.asarray(np.hypot(r_xy * sin1, in_plane + r_xy * vers1))

    elbow_upper = combined(UPPER_ARM_MM * chord[:, 1], UPPER_ARM_MM * cos_max)
    elbow_fore = combined(UPPER_ARM_MM * chord[:, 1], np.full(half.shape[0], UPPER_ARM_MM))
    reach = _foretip_reach_mm(hi_deg[:, 2])
    tip = combined(FOREARM_MM * chord[:, 2] + reach * chord[:, 1], reach)
    return np.stack([elbow_upper, elbow_fore, tip], axis=1)


def _plane_slack_mm(
    h1: FloatArray, h2: FloatArray, h3: FloatArray, reach: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Taylor remainders of n·P over a box (half-widths h, radians) for the elbow and fore-tip.

    For a fixed unit n, n·P(q) is a trigonometric polynomial whose second derivatives
    are bounded by distances from the joint axes: |∂²/∂θi∂θj| <= the distance of P from
    the later joint's axis (220 mm for the elbow; reach, reach and 160 mm for the
    fore-tip).  So n·P(q) >= n·P(c) + ∇(n·P)(c)·(q − c) − ½ Σ M_ij h_i h_j.
    """
    s12 = (h1 + h2) ** 2
    elbow = 0.5 * UPPER_ARM_MM * s12
    tip = 0.5 * (reach * s12 + FOREARM_MM * ((h1 + h2 + h3) ** 2 - s12))
    return elbow, tip


def _closest_on_link(
    obstacle: Obstacle, a: Vec, b: Vec, iterations: int
) -> tuple[FloatArray, Vec, Vec, FloatArray]:
    """The link's point nearest the obstacle and a supporting half-space there.

    The signed distance is convex along the link, so its slope ∇sd·(b − a) is
    increasing: its root is bracketed in [0, 1] and found by false position (Illinois).
    Returns (t of the point, the point, n, b) with {y: n·y <= b} containing the
    obstacle; the plane is valid whatever the accuracy of t, which only makes it tight.
    """
    d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])

    def slope(t: FloatArray, rows: IntArray | slice) -> FloatArray:
        x = (a[0][rows] + t * d[0][rows], a[1][rows] + t * d[1][rows], a[2][rows] + t * d[2][rows])
        n = gradient(obstacle, x)
        return n[0] * d[0][rows] + n[1] * d[1][rows] + n[2] * d[2][rows]

    m = a[0].size
    everything = slice(None)
    f_lo, f_hi = slope(np.zeros(m), everything), slope(np.ones(m), everything)
    t = np.where(f_lo >= 0.0, 0.0, 1.0)
    inner = np.flatnonzero((f_lo < 0.0) & (f_hi > 0.0))
    if inner.size:
        lo, hi, f_lo, f_hi = np.zeros(inner.size), np.ones(inner.size), f_lo[inner], f_hi[inner]
        for _ in range(iterations):
            span = f_hi - f_lo  # opposite signs, unless the root was hit exactly
            c = hi - f_hi * (hi - lo) / np.where(span == 0.0, 1.0, span)
            f_c = slope(c, inner)
            same = f_c * f_hi > 0.0  # the root stays on the lo side: halve f_lo (Illinois)
            lo, f_lo = np.where(same, lo, hi), np.where(same, 0.5 * f_lo, f_hi)
            hi, f_hi = c, f_c
        t[inner] = hi
    x = (a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2])
    n, off = support_plane(obstacle, x)
    return t, x, n, off


def _arm(
    t1: FloatArray, t2: FloatArray, t3: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Forward kinematics by components (radians; cell/robot.py): the elbow's and the
    fore-tip's (r, z) in the arm's vertical plane, and cos θ1, sin θ1 of that plane."""
    r_e, z_e = UPPER_ARM_MM * np.cos(t2), UPPER_ARM_MM * np.sin(t2)
    fore = t2 + t3 - np.pi
    r_t, z_t = r_e + FOREARM_MM * np.cos(fore), z_e + FOREARM_MM * np.sin(fore)
    return r_e, z_e, r_t, z_t, np.cos(t1), np.sin(t1)


# per part (upper arm, forearm, gripper): weights of the elbow and the fore-tip in the
# part's two ends (the origin has neither)
_START_ELBOW = np.array([0.0, 1.0, 0.0])
_START_TIP = np.array([0.0, 0.0, 1.0])
_END_ELBOW = np.array([1.0, 0.0, 0.0])
_END_TIP = np.array([0.0, 1.0, 1.0])


def box_bounds(
    obstacle: Obstacle,
    lo_deg: FloatArray,
    hi_deg: FloatArray,
    model: RobotModel,
    bounding: Sphere | None = None,
    known_clear: BoolArray | None = None,
    nodes_deg: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[BoolArray, BoolArray, FloatArray, BoolArray, FloatArray]:
    """Classify joint boxes against one convex obstacle.

    The parts (upper arm, forearm, gripper) not yet proven clear form one batch of
    segments (the gripper's centre is a segment of length 0; a gripper no larger than
    the forearm's radius lies inside the forearm capsule and is not tested).  Each is first tested
    against the obstacle's enclosing sphere with the motion bound (`part_motion_mm`),
    which clears far boxes cheaply.  A near segment gets a supporting half-space of the
    obstacle, tight at its point nearest the obstacle in the box's centre configuration
    (`cell.support`); the plane distance is linear along the segment, so its smallest
    value over the box is at one of the ends, and for each end it is bounded below by
    the plane distance at the centre minus the smaller of the end's motion bound and
    the first-order change plus the Taylor remainder (`_plane_slack_mm`).  The
    first-order term counts only motion towards the plane, so boxes that move the arm
    along the obstacle's surface are decided without subdivision.  The clearance is
    also evaluated exactly at one point of the part (an attained value) at the centre
    and at the corner where the first-order model is smallest.

    Args:
        obstacle: a convex obstacle (a `Slice` is transformed piece by piece).
        lo_deg: lower corners. Shape (n, 3).
        hi_deg: upper corners. Shape (n, 3).
        model: the robot's radii.
        bounding: a sphere containing the obstacle, for the cheap first test.
        known_clear: parts already proven clear over an enclosing box. Shape (n, 3).
        nodes_deg: the corners (lo, hi) of the box spanned by the grid nodes inside
            each box (default: the boxes themselves), for `touching`.

    Returns:
        (clear: no configuration of the box touches, touching: every configuration
        of the nodes' box touches, so every unit of a box of units does), each shape
        (n,); the smallest clearance attained at a configuration of the box by a part
        not proven clear (n,) (+inf if none; <= 0: a configuration touches); the parts
        proven clear over the box, shape (n, 3); and the fore-tip's motion bound (n,).
    """
    n = lo_deg.shape[0]
    part_clear = np.zeros((n, 3), dtype=np.bool_) if known_clear is None else known_clear.copy()
    if model.gripper_radius_mm <= model.forearm_radius_mm:
        # the gripper sphere lies inside the forearm capsule (centred on its end): the
        # forearm's decisions cover it
        part_clear[:, 2] = True
    lo, hi = np.radians(lo_deg), np.radians(hi_deg)
    q0 = (lo + hi) / 2.0
    h = (hi - lo) / 2.0
    g = part_motion_mm(lo_deg, hi_deg)
    g_nodes = g if nodes_deg is None else part_motion_mm(*nodes_deg)
    box, part = np.nonzero(~part_clear)  # the batch of segments
    touching = np.zeros(n, dtype=np.bool_)
    attained = np.full((n, 3), np.inf)
    if box.size:
        q, hb = q0[box], h[box]
        arm = _arm(q0[:, 0], q0[:, 1], q0[:, 2])  # per box, then per segment
        r_e, z_e, r_t, z_t, c1, s1 = (v[box] for v in arm)
        ae, at, be, bt = _START_ELBOW[part], _START_TIP[part], _END_ELBOW[part], _END_TIP[part]
        ra, za = ae * r_e + at * r_t, ae * z_e + at * z_t
        rb, zb = be * r_e + bt * r_t, be * z_e + bt * z_t
        gb = g[box, np.minimum(2, 2 * part)]  # upper arm: elbow; forearm, gripper: fore-tip
        ga = np.where(part == 0, 0.0, g[box, np.minimum(2, part)])  # origin, elbow, fore-tip
        radius = radii_mm(model)[part]
        dr, dz = rb - ra, zb - za
        near = np.ones(box.size, dtype=np.bool_)
        if bounding is not None:  # the segment point nearest the sphere's centre, in-plane
            cx, cy, cz = bounding.centre_mm
            cu, cv = cx * c1 + cy * s1, cy * c1 - cx * s1
            t = np.clip(
                ((cu - ra) * dr + (cz - za) * dz) / np.maximum(dr * dr + dz * dz, 1e-300), 0, 1
            )
            pr, pz = ra + t * dr - cu, za + t * dz - cz
            gap = np.sqrt(pr * pr + pz * pz + cv * cv) - bounding.radius_mm - np.maximum(ga, gb)
            near = gap - radius <= 0.0
            part_clear[box[~near], part[~near]] = True
            # a cheap attained value there: a box it shows touching needs no search
            i = np.flatnonzero(near)
            r0, z0 = ra[i] + t[i] * dr[i], za[i] + t[i] * dz[i]
            sd0 = obstacle.signed_distance(np.stack([r0 * c1[i], r0 * s1[i], z0], axis=-1))
            attained[box[i], part[i]] = sd0 - radius[i]
            hit = np.zeros(n, dtype=np.bool_)
            hit[box[i][sd0 - radius[i] <= 0.0]] = True
            na = np.where(part[i] == 0, 0.0, g_nodes[box[i], np.minimum(2, part[i])])
            nb = g_nodes[box[i], np.minimum(2, 2 * part[i])]
            touching[box[i][sd0 + na + t[i] * (nb - na) - radius[i] <= 0.0]] = True
            near &= ~hit[box]
        s = np.flatnonzero(near)
        if s.size:
            box, part = box[s], part[s]
            c1, s1, ra, za, rb, zb, dr, dz = (v[s] for v in (c1, s1, ra, za, rb, zb, dr, dz))
            ga, gb, radius, r_e, z_e, q, hb = (v[s] for v in (ga, gb, radius, r_e, z_e, q, hb))
            ae, at, be, bt = (v[s] for v in (ae, at, be, bt))
            a = (ra * c1, ra * s1, za)
            b = (rb * c1, rb * s1, zb)
            if isinstance(obstacle, HalfSpace):  # linear: the lower end is nearest
                t = (zb < za).astype(np.float64)
                x = tuple(a[k] + t * (b[k] - a[k]) for k in range(3))
                nvec, off = support_plane(obstacle, x)  # type: ignore[arg-type]
            else:
                t, x, nvec, off = _closest_on_link(obstacle, a, b, CLOSEST_ITERATIONS)
            nu = nvec[0] * c1 + nvec[1] * s1  # n along the arm's plane
            nv = nvec[1] * c1 - nvec[0] * s1  # n across it
            nz = nvec[2]
            rem_e, rem_t = _plane_slack_mm(
                hb[:, 0], hb[:, 1], hb[:, 2], _foretip_reach_mm(np.degrees(q[:, 2] + hb[:, 2]))
            )

            def end_bound(
                r: FloatArray, z: FloatArray, tip: FloatArray, elbow: FloatArray, motion: FloatArray
            ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
                """Lower bound over the box of n·P − b at an end P = (r, z) (tip, elbow:
                its weights of the fore-tip and the elbow)."""
                d1, d2 = r * nv, r * nz - z * nu
                d3 = tip * ((r - r_e) * nz - (z - z_e) * nu)
                first = np.abs(d1) * hb[:, 0] + np.abs(d2) * hb[:, 1] + np.abs(d3) * hb[:, 2]
                low = (
                    r * nu + z * nz - off - np.minimum(first + tip * rem_t + elbow * rem_e, motion)
                )
                return low, d1, d2, d3

            low_a, a1, a2, a3 = end_bound(ra, za, at, ae, ga)
            low_b, b1, b2, b3 = end_bound(rb, zb, bt, be, gb)
            use_a = low_a < low_b
            part_clear[box, part] = np.minimum(low_a, low_b) - radius > 0.0
            upper = obstacle.signed_distance(np.stack(x, axis=-1))
            na = np.where(part == 0, 0.0, g_nodes[box, np.minimum(2, part)])
            nb = g_nodes[box, np.minimum(2, 2 * part)]
            touching[box[upper + na + t * (nb - na) - radius <= 0.0]] = True
            # the corner where the first-order model of the nearer end is least
            q_w = (
                q
                - np.sign(
                    np.stack(
                        [np.where(use_a, a1, b1), np.where(use_a, a2, b2), np.where(use_a, a3, b3)],
                        axis=1,
                    )
                )
                * hb
            )
            re_w, ze_w, rt_w, zt_w, c_w, s_w = _arm(q_w[:, 0], q_w[:, 1], q_w[:, 2])
            r_w = (1.0 - t) * (ae * re_w + at * rt_w) + t * (be * re_w + bt * rt_w)
            z_w = (1.0 - t) * (ae * ze_w + at * zt_w) + t * (be * ze_w + bt * zt_w)
            corner = obstacle.signed_distance(np.stack([r_w * c_w, r_w * s_w, z_w], axis=-1))
            attained[box, part] = np.minimum(
                attained[box, part], np.minimum(upper, corner) - radius
            )
    clear = np.asarray(part_clear.all(axis=1))
    least = attained.min(axis=1)
    least[clear] = np.inf
    return clear, np.asarray(touching & ~clear), least, part_clear, np.asarray(g[:, 2])


def _xy_disc(obstacle: Obstacle) -> tuple[FloatArray, float] | None:
    """A disc (centre, radius) containing the obstacle seen from above; None if unbounded."""
    lo, hi = obstacle.bounds()
    if not np.all(np.isfinite(lo[:2])) or not np.all(np.isfinite(hi[:2])):
        return None
    centre = (lo[:2] + hi[:2]) / 2.0
    return centre, float(np.linalg.norm(hi[:2] - centre))


def _near_plane(edges1: FloatArray, centre_xy: FloatArray, reach_mm: float) -> BoolArray:
    """θ1 units whose vertical arm plane comes within reach_mm of the point centre_xy."""
    a, b = np.radians(edges1[:-1]), np.radians(edges1[1:])
    phi = math.atan2(centre_xy[1], centre_xy[0])
    dist = float(np.linalg.norm(centre_xy))
    contains = np.mod(phi - a, np.pi) <= (b - a)
    perp = dist * np.minimum(np.abs(np.sin(phi - a)), np.abs(np.sin(phi - b)))
    return np.asarray(contains | (perp <= reach_mm + 1e-9))


def _root_boxes(
    shape: tuple[int, int, int], t1_units: BoolArray, size: int
) -> tuple[IntArray, IntArray]:
    """Boxes of size³ units tiling the runs of relevant θ1 units: (first, stop) indices."""
    idx = np.flatnonzero(t1_units)
    if idx.size == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    t1 = np.concatenate([np.arange(s, e, size) for s, e in zip(starts, stops, strict=True)])
    t1_stop = np.minimum(t1 + size, stops[np.searchsorted(stops, t1, side="right")])
    first = [t1, np.arange(0, shape[1], size), np.arange(0, shape[2], size)]
    stop = [t1_stop, np.minimum(first[1] + size, shape[1]), np.minimum(first[2] + size, shape[2])]
    i, j, k = (m.ravel() for m in np.meshgrid(*(np.arange(f.size) for f in first), indexing="ij"))
    a = np.stack([first[0][i], first[1][j], first[2][k]], axis=1)
    b = np.stack([stop[0][i], stop[1][j], stop[2][k]], axis=1)
    return a, b


def _transform(
    obstacle: Obstacle,
    edges: tuple[FloatArray, FloatArray, FloatArray],
    model: RobotModel,
    t1_units: BoolArray,
    refine_stop_mm: float,
) -> tuple[BoolArray, dict[str, int]]:
    """The exact method for one obstacle on the units given by their edges."""
    shape = (edges[0].size - 1, edges[1].size - 1, edges[2].size - 1)
    blocked = np.zeros(shape, dtype=np.bool_)
    step_deg = float(edges[1][2] - edges[1][1])  # an unclipped unit
    first_node = np.array([edges[k][0] for k in range(3)])

    def node_deg(index: IntArray) -> FloatArray:
        return np.asarray(first_node + step_deg * index)

    a, b = _root_boxes(shape, t1_units, max(1, round(ROOT_DEG / step_deg)))
    lo = np.stack([edges[k][a[:, k]] for k in range(3)], axis=1)
    hi = np.stack([edges[k][b[:, k]] for k in range(3)], axis=1)
    depth = np.zeros(a.shape[0], dtype=np.int64)
    known = np.zeros((a.shape[0], 3), dtype=np.bool_)  # parts proven clear over the box
    stats = {"evaluated": 0, "undecided": 0}
    bounding = None if isinstance(obstacle, HalfSpace) else enclosing_sphere(obstacle)
    while a.shape[0]:
        single = np.all(b - a == 1, axis=1)
        if np.any(single):  # drop sub-boxes of units already known to be BLOCKED
            keep = ~single | ~blocked[a[:, 0], a[:, 1], a[:, 2]]
            a, b, lo, hi, depth, single, known = (
                a[keep],
                b[keep],
                lo[keep],
                hi[keep],
                depth[keep],
                single[keep],
                known[keep],
            )
        stats["evaluated"] += a.shape[0]
        nodes = None if single.all() else (node_deg(a), node_deg(b - 1))  # only whole boxes
        clear, touching, attained, known, tip_motion = box_bounds(
            obstacle, lo, hi, model, bounding, known, nodes
        )
        # a box of several units must touch everywhere; within one unit one contact is enough
        inside = np.where(single, attained <= 0.0, touching)
        # a unit with a configuration within refine_stop_mm of contact is not refined further
        settled = (
            (depth >= MAX_REFINE_DEPTH)
            | (attained <= refine_stop_mm)
            | (tip_motion <= refine_stop_mm)
        )
        undecided = ~clear & ~inside & single & settled
        stats["undecided"] += int(np.count_nonzero(undecided))
        full = inside | undecided
        for i in np.flatnonzero(full & ~single):
            blocked[a[i, 0] : b[i, 0], a[i, 1] : b[i, 1], a[i, 2] : b[i, 2]] = True
        unit = full & single
        blocked[a[unit, 0], a[unit, 1], a[unit, 2]] = True
        split = ~clear & ~full
        a, b, lo, hi, depth, parent = _children(
            a[split], b[split], lo[split], hi[split], depth[split], edges
        )
        known = known[split][parent]  # a part clear over a box is clear over its halves
    return blocked, stats


def _children(
    a: IntArray,
    b: IntArray,
    lo: FloatArray,
    hi: FloatArray,
    depth: IntArray,
    edges: tuple[FloatArray, FloatArray, FloatArray],
) -> tuple[IntArray, IntArray, FloatArray, FloatArray, IntArray, IntArray]:
    """Halve boxes: a box of several units along every axis wider than one unit (at the
    middle unit); a single unit in angle, along the joint that moves the fore-tip most.
    Returns the children and, for each, the index of its parent."""
    single = np.all(b - a == 1, axis=1)
    # several units: up to 8 children
    ma, mb = a[~single], b[~single]
    mid = np.where(mb - ma > 1, (ma + mb) // 2, mb)
    ca = np.where(_SPLITS[None] == 1, mid[:, None], ma[:, None])
    cb = np.where(_SPLITS[None] == 1, mb[:, None], mid[:, None])
    ok = (ca < cb).all(axis=2)
    m_parent = np.broadcast_to(np.flatnonzero(~single)[:, None], ok.shape)[ok]
    ca, cb = ca[ok], cb[ok]
    m_lo = np.stack([edges[k][ca[:, k]] for k in range(3)], axis=1)
    m_hi = np.stack([edges[k][cb[:, k]] for k in range(3)], axis=1)
    m_depth = np.zeros(ca.shape[0], dtype=np.int64)
    # one unit: halve every joint whose motion is at least half the largest one's
    s_lo, s_hi = lo[single], hi[single]
    reach = _foretip_reach_mm(s_hi[:, 2])
    weight = (s_hi - s_lo) * np.stack([reach, reach, np.full(reach.shape, FOREARM_MM)], axis=1)
    halve = weight >= 0.5 * weight.max(axis=1, keepdims=True)  # (m, 3)
    upper_half = _SPLITS[None] == 1  # (1, 8, 3)
    valid = ~(upper_half & ~halve[:, None, :]).any(axis=2)  # (m, 8)
    mid = ((s_lo + s_hi) / 2.0)[:, None, :]
    c_lo = np.where(upper_half & halve[:, None, :], mid, s_lo[:, None, :])[valid]
    c_hi = np.where(~upper_half & halve[:, None, :], mid, s_hi[:, None, :])[valid]
    s_parent = np.broadcast_to(np.flatnonzero(single)[:, None], valid.shape)[valid]
    return (
        np.concatenate([ca, a[s_parent]]),
        np.concatenate([cb, b[s_parent]]),
        np.concatenate([m_lo, c_lo]),
        np.concatenate([m_hi, c_hi]),
        np.concatenate([m_depth, depth[s_parent] + 1]),
        np.concatenate([m_parent, s_parent]),
    )


def _convex(obstacles: Sequence[Obstacle]) -> list[Obstacle]:
    """The obstacles with each `Slice` replaced by its convex pieces (BLOCKED is their union)."""
    return [p for o in obstacles for p in (o.convex_pieces() if isinstance(o, Slice) else (o,))]


def _exact(
    obstacles: Sequence[Obstacle], grid: JointGrid, model: RobotModel, refine_stop_mm: float
) -> BoolArray:
    edges = _unit_edges(grid)
    reach = float(radii_mm(model).max())
    blocked = grid.empty()
    for obstacle in _convex(obstacles):
        if isinstance(obstacle, HalfSpace):  # the same for every base angle: one plane, copied
            plane_edges = (np.zeros(2), edges[1], edges[2])
            plane, stats = _transform(
                obstacle, plane_edges, model, np.ones(1, np.bool_), refine_stop_mm
            )
            one = np.broadcast_to(plane, grid.shape)
        else:
            disc = _xy_disc(obstacle)
            assert disc is not None  # every other shape is bounded
            t1_units = _near_plane(edges[0], disc[0], disc[1] + reach)
            one, stats = _transform(obstacle, edges, model, t1_units, refine_stop_mm)
        log.debug("exact %s: %d blocked, %s", obstacle, int(one.sum()), stats)
        blocked |= one
    return blocked


def enclosing_sphere(obstacle: Obstacle) -> Sphere:
    """A sphere containing the obstacle (§4.6): the smallest one for the symmetric shapes."""
    if isinstance(obstacle, Sphere):
        return obstacle
    if isinstance(obstacle, HalfSpace):
        raise ValueError("the sphere model needs a bounded obstacle, not the bench half-space")
    if isinstance(obstacle, Cylinder):
        centre, _, r, half = obstacle._frame
        return Sphere((centre[0], centre[1], centre[2]), math.hypot(r, half), name=obstacle.name)
    if isinstance(obstacle, Box):
        centre, _, half3 = obstacle._frame
        return Sphere(
            (centre[0], centre[1], centre[2]), float(np.linalg.norm(half3)), name=obstacle.name
        )
    verts = (
        np.asarray(obstacle.vertices_mm)
        if isinstance(obstacle, Polyhedron)
        else np.concatenate([np.asarray(p.vertices_mm) for p in obstacle.convex_pieces()])
    )
    centre = (verts.min(axis=0) + verts.max(axis=0)) / 2.0
    radius = float(np.linalg.norm(verts - centre, axis=1).max())
    return Sphere(
        (float(centre[0]), float(centre[1]), float(centre[2])), radius, name=obstacle.name
    )


def slice_model(obstacle: Obstacle) -> Slice:
    """The §4.7 five-number model from the footprint's bounding rectangle and the height."""
    if isinstance(obstacle, Slice):
        return obstacle
    lo, hi = obstacle.bounds()
    if not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi[:2])):
        raise ValueError("the slice model needs a bounded obstacle, not the bench half-space")
    corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    d_max = float(np.linalg.norm(corners, axis=1).max())
    nearest = np.clip(np.zeros(2), lo[:2], hi[:2])
    d_min = float(np.linalg.norm(nearest))
    height = float(hi[2] - BENCH_Z_MM)
    if d_min == 0.0:  # the base axis is under the footprint: every base angle
        return Slice(-180.0, 0.0, 0.0, max(d_max, 1e-6), height, name=obstacle.name)
    centre = (lo[:2] + hi[:2]) / 2.0
    phi = math.atan2(centre[1], centre[0])
    rel = np.mod(np.arctan2(corners[:, 1], corners[:, 0]) - phi + np.pi, 2 * np.pi) - np.pi
    t1 = np.degrees(phi + rel)
    # a point or a radial line has no width: pad it (outwards, so still conservative)
    pad = 1e-6
    t1_lo, t1_hi = float(t1.min()), max(float(t1.max()), float(t1.min()) + pad)
    return Slice(t1_lo, t1_hi, d_min, max(d_max, d_min + pad), height, name=obstacle.name)


def _slices(
    obstacles: Sequence[Obstacle], grid: JointGrid, model: RobotModel, refine_stop_mm: float
) -> BoolArray:
    edges = _unit_edges(grid)
    reach = float(radii_mm(model).max())
    blocked = grid.empty()
    plane_edges = (np.zeros(2), edges[1], edges[2])
    for obstacle in obstacles:
        s = slice_model(obstacle)
        height = s.top_z_mm - BENCH_Z_MM
        mid = (s.d_min_mm + s.d_max_mm) / 2.0
        size = (s.d_max_mm - s.d_min_mm, 1.0, height)
        rectangles = [Box((mid, 0.0), size), Box((-mid, 0.0), size)]  # in the plane θ1 = 0
        plane = np.zeros((1, *grid.shape[1:]), dtype=np.bool_)
        for rect in rectangles:
            plane |= _transform(rect, plane_edges, model, np.ones(1, np.bool_), refine_stop_mm)[0]
        if s.d_min_mm <= reach:
            t1_units = np.ones(grid.shape[0], dtype=np.bool_)
        else:
            grow = math.degrees(math.asin(reach / s.d_min_mm))
            lo_e, hi_e = edges[0][:-1], edges[0][1:]
            # angular distance (mod 180°) of each θ1 unit from [t1_min, t1_max]
            centre, half = (s.t1_min_deg + s.t1_max_deg) / 2.0, (s.t1_max_deg - s.t1_min_deg) / 2.0
            mid_e, half_e = (lo_e + hi_e) / 2.0, (hi_e - lo_e) / 2.0
            gap = np.abs(np.mod(mid_e - centre + 90.0, 180.0) - 90.0) - half - half_e
            t1_units = gap <= grow
        blocked[t1_units] |= plane[0]
    return blocked


def _spheres(
    obstacles: Sequence[Obstacle], grid: JointGrid, model: RobotModel, refine_stop_mm: float
) -> BoolArray:
    return _exact([enclosing_sphere(o) for o in obstacles], grid, model, refine_stop_mm)


def blocked_units(
    obstacles: Sequence[Obstacle],
    grid: JointGrid = DEFAULT_GRID,
    model: RobotModel = DEFAULT_MODEL,
    method: Method | str = "exact",
    *,
    refine_stop_mm: float = REFINE_STOP_MM,
) -> BoolArray:
    """BLOCKED units of the grid for the obstacles.

    Args:
        obstacles: obstacle models (empty: nothing blocked).
        grid: the joint grid.
        model: the robot's radii (margin included).
        method: "exact" (conservative, gap-free, default), "slices" (§4.7) or "spheres" (§4.6).
        refine_stop_mm: stop splitting a unit when a configuration in a sub-box comes
            within this of the obstacle, or no point can move more than this in it
            (larger: a thicker shell of over-blocked units, a little faster; > 0).

    Returns:
        Boolean array of `grid.shape`, axes (θ1, θ2, θ3); True = BLOCKED.

    Raises:
        ValueError: unknown method, or a model that cannot represent an obstacle.
    """
    if not refine_stop_mm > 0:
        raise ValueError(f"refine_stop_mm must be > 0, got {refine_stop_mm}")
    if method == "exact":
        return _exact(obstacles, grid, model, refine_stop_mm)
    if method == "slices":
        return _slices(obstacles, grid, model, refine_stop_mm)
    if method == "spheres":
        return _spheres(obstacles, grid, model, refine_stop_mm)
    raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
