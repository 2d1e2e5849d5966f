"""The transform of obstacles into BLOCKED units of joint space (§4.5–4.8).

A unit (node ± step/2, clipped to the limits; cell/grid.py) is BLOCKED if the robot
model meets an obstacle at *any* configuration inside it (§4.5).  Three methods:

``exact`` (default) — conservative and gap-free.  Joint space is cut into boxes of
units, coarse first (`ROOT_DEG`), and each is searched depth first by the compiled
kernel (`cell.kernel`).  For a box with centre c and half-widths h, each part of the
robot (upper-arm capsule, forearm capsule, gripper sphere) is certified clear of the
convex obstacle by a supporting half-space {n·y <= b} of the obstacle: n·x − b is
linear along a link, so its least value over the box is at one of the link's two ends,
and for each end it is bounded below by its value at c minus the smaller of (i) how far
the end can move in the box (`cell.kernel.part_motion_mm`: each joint turns the points
beyond it about its axis) and (ii) the first-order change Σ|∂(n·P)/∂θi|·hi plus a
Taylor remainder.  The plane is taken at the part's point nearest the obstacle in
configuration c (false position on the slope of the signed distance along the link),
where it is tight; any plane is valid, so the search's accuracy only affects speed.  Far
boxes are cleared first against the obstacle's enclosing sphere with the motion bound
alone.  If the bound exceeds the part's radius for every part the whole box is CLEAR.
The clearance is also evaluated exactly at one point of each part (an attained value)
in the centre configuration and at the corner where the first-order model is least; if
it is <= 0 a unit is BLOCKED; a box of several units is BLOCKED as a whole if a point
stays inside the obstacle at every node of the box.  Otherwise the box is split: a box
of several units at its middle units, a single unit into halves along every joint whose
motion is at least half the largest, until one of its configurations comes within
`REFINE_STOP_MM` of the obstacle (or no point can move more than that in a sub-box); a
unit still undecided then is BLOCKED.  So no unit is CLEAR in which the robot can touch
the obstacle, and an over-blocked unit has a configuration within about
`REFINE_STOP_MM` of it.  Work is restricted to the base angles whose vertical arm plane
comes within the robot's radius of the obstacle; the bench half-space is the same for
every base angle, so one (θ2, θ3) plane is computed and copied; a `Slice` (not convex)
is transformed as the union of its convex pieces.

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
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

from cell import kernel
from cell.collision import radii_mm
from cell.grid import DEFAULT_GRID, JointGrid
from cell.kernel import encode
from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Polyhedron, Slice, Sphere
from cell.robot import (
    BENCH_Z_MM,
    DEFAULT_MODEL,
    RobotModel,
)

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

ROOT_DEG = 40.0
"""Edge of the first boxes, in degrees (rounded to whole units, at least one).  Large:
the depth-first search costs per box evaluated, and a large far box is cleared at once."""


def _unit_edges(grid: JointGrid) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unit boundaries per joint in degrees (n_k + 1 values, clipped to the limits)."""
    edges = []
    for k in range(3):
        e = grid.lower_deg[k] + grid.step_deg * (np.arange(grid.shape[k] + 1) - 0.5)
        edges.append(np.clip(e, grid.lower_deg[k], grid.upper_deg[k]))
    return edges[0], edges[1], edges[2]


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
    """The exact method for one convex obstacle on the units given by their edges."""
    shape = (edges[0].size - 1, edges[1].size - 1, edges[2].size - 1)
    blocked = np.zeros(shape, dtype=np.bool_)
    step_deg = float(edges[1][2] - edges[1][1])  # an unclipped unit
    a, b = _root_boxes(shape, t1_units, max(1, round(ROOT_DEG / step_deg)))
    if isinstance(obstacle, HalfSpace):
        bounding = np.array([0.0, 0.0, 0.0, -1.0])  # none: unbounded
    else:
        sphere = enclosing_sphere(obstacle)
        bounding = np.array([*sphere.centre_mm, sphere.radius_mm])
    padded = np.full((3, max(e.size for e in edges)), np.nan)
    for k in range(3):
        padded[k, : edges[k].size] = edges[k]
    evaluated, undecided = kernel.transform(
        encode(obstacle), bounding, radii_mm(model), padded, a, b, refine_stop_mm, blocked
    )
    return blocked, {"evaluated": evaluated, "undecided": undecided}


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


def warm_up() -> float:
    """Load the compiled kernel now (compile it, the first time on a machine): a daemon
    calls this at start so that its first real transform is not the one that waits.
    Returns the seconds it took."""
    start = time.perf_counter()
    blocked_units([Sphere((0.0, 300.0, 0.0), 10.0)], JointGrid(10.0))
    return time.perf_counter() - start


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
