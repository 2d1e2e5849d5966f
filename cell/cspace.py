"""The transform of obstacles into BLOCKED units of joint space (§4.5–4.8).

A unit (node ± step/2, clipped to the limits; cell/grid.py) is BLOCKED if the robot
model meets an obstacle at *any* configuration inside it (§4.5).  Every method is
conservative: no unit is CLEAR in which the robot model touches the obstacle.  Methods:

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
box in the arm's plane; the (θ2, θ3) slice of the arm reaching forwards to it is
copied to every θ1 unit whose plane comes within the robot's radius of the
footprint's angular range, the slice of the arm reaching backwards over the base to
its mirror image to the opposite θ1 units.  Much coarser than exact.

``spheres``, ``two_spheres``, ``four_spheres`` — the §4.6 / §4.9 models: each
obstacle is replaced by 1, 2 or 4 spheres enclosing equal slabs of it
(`sphere_cover`), transformed with the exact method.

``semi_solid``, ``hollow`` — §4.8(a), (b): the one-sphere model found by other
searches (expanded two units at a time and its edge refined; its surface followed,
the inside filled untested).  They block what ``spheres`` blocks.

An obstacle of unknown height is first cut at the arm's reach (`bounded_height`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from cell import kernel
from cell.collision import radii_mm
from cell.grid import DEFAULT_GRID, JointGrid
from cell.kernel import encode
from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Polyhedron, Slice, Sphere
from cell.robot import BENCH_Z_MM, DEFAULT_MODEL, REACH_MM, UPPER_ARM_MM, RobotModel

log = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

Method = Literal[
    "exact", "slices", "spheres", "two_spheres", "four_spheres", "semi_solid", "hollow"
]
METHODS: tuple[str, ...] = (
    "exact",
    "slices",
    "spheres",
    "two_spheres",
    "four_spheres",
    "semi_solid",
    "hollow",
)
SPHERE_COUNTS: dict[str, int] = {"spheres": 1, "two_spheres": 2, "four_spheres": 4}
"""The sphere models (§4.6, §4.9): how many spheres each obstacle becomes."""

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
    step_deg = float(edges[1][2] - edges[1][1])  # an unclipped unit
    a, b = _root_boxes(shape, t1_units, max(1, round(ROOT_DEG / step_deg)))
    return _transform_boxes(obstacle, edges, model, a, b, refine_stop_mm)


def _transform_boxes(
    obstacle: Obstacle,
    edges: tuple[FloatArray, FloatArray, FloatArray],
    model: RobotModel,
    a: IntArray,
    b: IntArray,
    refine_stop_mm: float,
) -> tuple[BoolArray, dict[str, int]]:
    """The exact method for one convex obstacle on the boxes of units [a, b) (unit indices);
    units outside every box stay CLEAR."""
    shape = (edges[0].size - 1, edges[1].size - 1, edges[2].size - 1)
    blocked = np.zeros(shape, dtype=np.bool_)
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
    return sphere_cover(obstacle, 1)[0]


def sphere_cover(obstacle: Obstacle, count: int) -> tuple[Sphere, ...]:
    """`count` spheres whose union contains the obstacle (§4.6; §4.9: "two smaller spheres
    and then four spheres").

    The obstacle is cut across its longest axis into `count` equal slabs and each slab
    becomes its smallest enclosing sphere: a cylinder is cut along its own axis (the
    can into two 70 mm or four 35 mm tall pieces), a box along its longest side, a
    polyhedron or a slice along the longest side of its bounding box (each slab of that
    box enclosed, the one sphere from the vertices).  A sphere stays itself.

    Raises:
        ValueError: a count < 1, or the bench half-space (unbounded).
    """
    if count < 1:
        raise ValueError(f"a sphere cover needs count >= 1, got {count}")
    if isinstance(obstacle, Sphere):
        return (obstacle,)
    if isinstance(obstacle, HalfSpace):
        raise ValueError("the sphere model needs a bounded obstacle, not the bench half-space")
    if isinstance(obstacle, Cylinder):
        centre, k, r, half = obstacle._frame
        radius = math.hypot(r, half / count)
        return _slab_spheres(centre, np.eye(3)[k], half, count, radius, obstacle.name)
    if isinstance(obstacle, Box):
        centre, rot, half3 = obstacle._frame
        k = int(np.argmax(half3))
        radius = _slab_radius(half3, k, count)
        return _slab_spheres(centre, rot[:, k], half3[k], count, radius, obstacle.name)
    if count == 1:
        verts = (
            np.asarray(obstacle.vertices_mm)
            if isinstance(obstacle, Polyhedron)
            else np.concatenate([np.asarray(p.vertices_mm) for p in obstacle.convex_pieces()])
        )
        centre = (verts.min(axis=0) + verts.max(axis=0)) / 2.0
        radius = float(np.linalg.norm(verts - centre, axis=1).max())
        return (
            Sphere((float(centre[0]), float(centre[1]), float(centre[2])), radius, obstacle.name),
        )
    lo, hi = obstacle.bounds()
    half3 = (hi - lo) / 2.0
    k = int(np.argmax(half3))
    radius = _slab_radius(half3, k, count)
    return _slab_spheres((lo + hi) / 2.0, np.eye(3)[k], half3[k], count, radius, obstacle.name)


def _slab_radius(half3: FloatArray, k: int, count: int) -> float:
    """Half the diagonal of one of `count` equal slabs across axis k of a box (half-sizes)."""
    return float(np.linalg.norm(np.where(np.arange(3) == k, half3 / count, half3)))


def _slab_spheres(
    centre: FloatArray, axis: FloatArray, half_length: float, count: int, radius: float, name: str
) -> tuple[Sphere, ...]:
    """Spheres of `radius` at the middles of `count` equal slabs along `axis` (a unit
    vector) of a solid centred on `centre`, `2·half_length` long along it."""
    offsets = (2.0 * np.arange(count) + 1.0 - count) * half_length / count
    return tuple(
        Sphere((float(c[0]), float(c[1]), float(c[2])), radius, name=name)
        for c in (centre + t * axis for t in offsets)
    )


def sphere_model(obstacle: Obstacle, count: int, model: RobotModel) -> tuple[Sphere, ...]:
    """The spheres the sphere methods transform for one obstacle: `sphere_cover` of it,
    with an obstacle of unknown height first cut at the arm's reach (`bounded_height`) and
    then covered piece by piece, `count` spheres for each piece as tall as the obstacle is
    wide: one sphere around a 564 mm column (the can of unknown height at Y = 310) meets
    the upper arm at the shoulder whatever the angles and blocks every unit, a stack of
    spheres r·√2 across only what the column blocks and a shell of about r·(√2 − 1)."""
    bounded = bounded_height(obstacle, model)
    if bounded is obstacle:
        return sphere_cover(obstacle, count)
    lo, hi = bounded.bounds()
    width = float(np.min(hi[:2] - lo[:2]))
    return sphere_cover(bounded, count * max(1, math.ceil((hi[2] - lo[2]) / width)))


def reach_envelope_mm(model: RobotModel) -> float:
    """No point of the robot model lies farther than this from the origin (the shoulder):
    the elbow's cap or the fore-tip's, whichever is farther (440 mm by default)."""
    return max(
        UPPER_ARM_MM + model.upper_arm_radius_mm,
        REACH_MM + max(model.forearm_radius_mm, model.gripper_radius_mm),
    )


def bounded_height(obstacle: Obstacle, model: RobotModel) -> Obstacle:
    """An obstacle of unknown height cut at the highest point the arm can reach above it.

    The vision reports an unrecognised object as an upright cylinder of infinite height
    (§4.7, §5.5; services/vision/templates.py).  Every point of the robot model lies within
    `reach_envelope_mm` R of the origin, and every point of the obstacle lies at least d
    (its footprint's nearest distance from the base axis) from that axis, so no point of
    it above Z = √(R² − d²) can meet the arm: cut there, the obstacle blocks exactly the
    units it blocked before (the exact and slice methods give the same units), but a model
    that encloses it (the spheres) no longer grows with a height nobody can reach.  Any
    other obstacle is returned as it is.
    """
    if isinstance(obstacle, Cylinder) and math.isinf(obstacle.height_mm):
        d_min = max(0.0, math.hypot(*obstacle.centre_mm) - obstacle.diameter_mm / 2.0)
    elif isinstance(obstacle, Slice) and math.isinf(obstacle.height_mm):
        d_min = obstacle.d_min_mm
    else:
        return obstacle
    top = math.sqrt(max(reach_envelope_mm(model) ** 2 - d_min**2, 0.0))
    return dataclasses.replace(obstacle, height_mm=top - BENCH_Z_MM)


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


def _angular_gap_deg(edges1: FloatArray, t1_min_deg: float, t1_max_deg: float) -> FloatArray:
    """For each θ1 unit, how far (degrees, mod 360; <= 0: overlapping) it lies from the
    base-angle range [t1_min, t1_max]."""
    lo_e, hi_e = edges1[:-1], edges1[1:]
    centre, half = (t1_min_deg + t1_max_deg) / 2.0, (t1_max_deg - t1_min_deg) / 2.0
    mid_e, half_e = (lo_e + hi_e) / 2.0, (hi_e - lo_e) / 2.0
    return np.asarray(np.abs(np.mod(mid_e - centre + 180.0, 360.0) - 180.0) - half - half_e)


def _slices(
    obstacles: Sequence[Obstacle], grid: JointGrid, model: RobotModel, refine_stop_mm: float
) -> BoolArray:
    """§4.7: one (θ2, θ3) slice reaching forwards, copied over the base angles the obstacle
    subtends, and one reaching backwards over the base, copied over the opposite angles.

    In the plane of base angle θ1 the arm reaches forwards (towards θ1) or, with the
    shoulder past 90° or the forearm folded back, backwards (towards θ1 + 180°).  An
    obstacle in the base-angle range [t1_min, t1_max] can be met forwards only from θ1
    within asin(r / Dmin) of that range (r: the robot's largest radius; every point of
    the arm lies within r of its half-plane), and backwards only from the opposite θ1.
    (Copying both slices to both ranges had blocked backward-reaching units in front of
    the obstacle and forward-reaching ones behind the base: about twice the units.)
    With Dmin <= r the base axis is within reach of the obstacle: every θ1, both slices.
    """
    edges = _unit_edges(grid)
    reach = float(radii_mm(model).max())
    blocked = grid.empty()
    plane_edges = (np.zeros(2), edges[1], edges[2])
    for obstacle in obstacles:
        s = slice_model(obstacle)
        height = s.top_z_mm - BENCH_Z_MM
        mid = (s.d_min_mm + s.d_max_mm) / 2.0
        size = (s.d_max_mm - s.d_min_mm, 1.0, height)
        for sign, turn in ((1.0, 0.0), (-1.0, 180.0)):  # forwards, backwards over the base
            rect = Box((sign * mid, 0.0), size)  # in the plane θ1 = 0
            plane = _transform(rect, plane_edges, model, np.ones(1, np.bool_), refine_stop_mm)[0]
            if s.d_min_mm <= reach:
                t1_units = np.ones(grid.shape[0], dtype=np.bool_)
            else:
                grow = math.degrees(math.asin(reach / s.d_min_mm))
                gap = _angular_gap_deg(edges[0], s.t1_min_deg + turn, s.t1_max_deg + turn)
                t1_units = gap <= grow
            blocked[t1_units] |= plane[0]
    return blocked


def _spheres(
    obstacles: Sequence[Obstacle],
    grid: JointGrid,
    model: RobotModel,
    refine_stop_mm: float,
    count: int,
) -> BoolArray:
    spheres = [s for o in obstacles for s in sphere_model(o, count, model)]
    return _exact(spheres, grid, model, refine_stop_mm)


_SIX = ndimage.generate_binary_structure(3, 1)


def _coarse_pass(
    sphere: Sphere,
    edges: tuple[FloatArray, FloatArray, FloatArray],
    model: RobotModel,
    refine_stop_mm: float,
) -> BoolArray:
    """The sphere transformed exactly on units of two grid steps (2×2×2 units; the last
    one along a joint may be a single unit), returned on the grid's own units: True for
    every unit of a BLOCKED coarse unit.  A unit left False is proven CLEAR."""
    e1, e2, e3 = (np.unique(np.append(e[::2], e[-1])) for e in edges)
    reach = float(radii_mm(model).max())
    t1_units = _near_plane(e1, np.asarray(sphere.centre_mm[:2]), sphere.radius_mm + reach)
    coarse, _ = _transform(sphere, (e1, e2, e3), model, t1_units, refine_stop_mm)
    n1, n2, n3 = (e.size - 1 for e in edges)
    return np.asarray(coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)[:n1, :n2, :n3])


def _semi_solid(
    obstacles: Sequence[Obstacle], grid: JointGrid, model: RobotModel, refine_stop_mm: float
) -> BoolArray:
    """§4.8(a) the semi-solid sphere: the one-sphere model expanded two units at a time,
    its edge found one unit at a time.

    The enclosing sphere is transformed first on units of two grid steps (`_coarse_pass`).
    A coarse unit CLEAR makes its units CLEAR (proven); a coarse unit BLOCKED whose six
    neighbours are all BLOCKED (or beyond a joint limit: the dissertation's
    "limit% + colis% = 6") is inside, and its units are set BLOCKED untested, like the
    dissertation's fill-in; the other BLOCKED coarse units are the edge, and only their
    units are transformed one by one (its ExpandIn).  So every unit the one-sphere model
    blocks is BLOCKED; a unit the fill-in set BLOCKED inside may be clear of the sphere
    (a hole in its joint-space shape).
    """
    edges = _unit_edges(grid)
    shape = np.asarray(grid.shape)
    blocked = grid.empty()
    for sphere in (s for o in obstacles for s in sphere_model(o, 1, model)):
        coarse = _coarse_pass(sphere, edges, model, refine_stop_mm)[::2, ::2, ::2]
        inside = ndimage.binary_erosion(coarse, _SIX, border_value=1)
        filled = inside.repeat(2, 0).repeat(2, 1).repeat(2, 2)[: shape[0], : shape[1], : shape[2]]
        first = 2 * np.argwhere(coarse & ~inside)
        fine, _ = _transform_boxes(
            sphere, edges, model, first, np.minimum(first + 2, shape), refine_stop_mm
        )
        blocked |= filled | fine
    return blocked


def _hollow(
    obstacles: Sequence[Obstacle], grid: JointGrid, model: RobotModel, refine_stop_mm: float
) -> BoolArray:
    """§4.8(b) the hollow sphere: only the surface of the one sphere's shape in joint space
    is tested; the inside is never tested, and is set BLOCKED so the model stays
    conservative.

    The dissertation's program followed that surface from one node at the top of the
    sphere and handed over the surface alone ("so that the path planning program would
    be unable to enter the sphere"); one seed can miss a second shape in joint space,
    and an inside left CLEAR tells a configuration check that an arm in the obstacle is
    clear.  Here the surface is followed from outside: `_coarse_pass` proves most of the
    grid CLEAR; then, wave by wave, the untested units next to a CLEAR one are tested
    (the kernel on each single unit) — CLEAR ones join the outside, BLOCKED ones are the
    surface and stop the wave.  What no wave reached is enclosed by the surface (or by
    the joint limits) and is BLOCKED untested.  A unit is CLEAR only if proven so.
    """
    edges = _unit_edges(grid)
    blocked = grid.empty()
    for sphere in (s for o in obstacles for s in sphere_model(o, 1, model)):
        unknown = _coarse_pass(sphere, edges, model, refine_stop_mm)
        clear = ~unknown
        tested = 0
        while True:
            front = unknown & ndimage.binary_dilation(clear, _SIX)
            if not front.any():
                break
            first = np.argwhere(front)
            hit, _ = _transform_boxes(sphere, edges, model, first, first + 1, refine_stop_mm)
            tested += len(first)
            blocked |= hit & front
            clear |= front & ~hit
            unknown &= ~front
        log.debug("hollow %s: %d units tested, %d inside untested", sphere, tested, unknown.sum())
        blocked |= unknown
    return blocked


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
        method: one of `METHODS`: "exact" (conservative, gap-free, default), "slices"
            (§4.7), "spheres", "two_spheres", "four_spheres" (§4.6, §4.9), "semi_solid",
            "hollow" (§4.8).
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
        return _exact([bounded_height(o, model) for o in obstacles], grid, model, refine_stop_mm)
    if method == "slices":
        return _slices([bounded_height(o, model) for o in obstacles], grid, model, refine_stop_mm)
    if method in SPHERE_COUNTS:
        return _spheres(obstacles, grid, model, refine_stop_mm, SPHERE_COUNTS[method])
    if method == "semi_solid":
        return _semi_solid(obstacles, grid, model, refine_stop_mm)
    if method == "hollow":
        return _hollow(obstacles, grid, model, refine_stop_mm)
    raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
