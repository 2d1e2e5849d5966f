"""Obstacle models of the dissertation (§4.4–4.8) with exact signed distances.

Every shape is a frozen dataclass with ``name: str = ""`` and three methods:

- ``signed_distance(points (..., 3)) -> (...)``: Euclidean distance in mm to the
  solid, negative inside (depth to the surface).  For the convex shapes it is exact
  and convex in the point, which `cell.collision` relies on to minimise it along a
  link exactly.
- ``bounds() -> (lo (3,), hi (3,))``: the axis-aligned bounding box in mm.
- ``footprint_xy(n) -> (N, 2)``: the top-down silhouette polygon (for the camera).

Objects described by an (x, y) centre stand on the bench top, Z = `BENCH_Z_MM`.
An upright cylinder of unknown height (``height_mm = math.inf``, §4.7 / §5.5)
extends to `UNKNOWN_TOP_Z_MM`, far above anything the robot model can reach, so
for the robot it is infinite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import ConvexHull

from cell.robot import BENCH_Z_MM, REACH_MM

FloatArray = npt.NDArray[np.float64]

UNKNOWN_TOP_Z_MM = 2.0 * REACH_MM
"""Top of an obstacle of unknown height: 760 mm, twice the arm's reach above the origin."""

SLICE_PIECE_MAX_DEG = 5.0
"""Angular width of the convex pieces an annular slice is covered by (outer error < 0.4 mm)."""

Vec3 = tuple[float, float, float]
Axis = Literal["x", "y", "z"]
_AXES: dict[str, int] = {"x": 0, "y": 1, "z": 2}


def _points(points: npt.ArrayLike) -> FloatArray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    return p


def _finite(name: str, values: tuple[float, ...]) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite, got {values}")


def _positive(name: str, value: float) -> None:
    if not value > 0 or math.isnan(value):
        raise ValueError(f"{name} must be > 0, got {value}")


def _box_sd(local: FloatArray, half: FloatArray) -> FloatArray:
    """Signed distance to an origin-centred axis-aligned box of half-sizes `half` (..., 3).

    Written per component: numpy reductions over a length-3 axis are slow.
    """
    qx = np.abs(local[..., 0]) - half[0]
    qy = np.abs(local[..., 1]) - half[1]
    qz = np.abs(local[..., 2]) - half[2]
    ox, oy, oz = np.maximum(qx, 0.0), np.maximum(qy, 0.0), np.maximum(qz, 0.0)
    inside = np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)
    return np.asarray(np.sqrt(ox * ox + oy * oy + oz * oz) + inside)


def _rect_sd(u: FloatArray, v: FloatArray, half_u: float, half_v: float) -> FloatArray:
    """Signed distance to the 2-D rectangle |u| <= half_u, |v| <= half_v."""
    qu = np.abs(u) - half_u
    qv = np.abs(v) - half_v
    ou, ov = np.maximum(qu, 0.0), np.maximum(qv, 0.0)
    return np.asarray(np.sqrt(ou * ou + ov * ov) + np.minimum(np.maximum(qu, qv), 0.0))


def _circle(radius_mm: float, n: int) -> FloatArray:
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return radius_mm * np.stack([np.cos(a), np.sin(a)], axis=1)


@dataclass(frozen=True)
class Sphere:
    """A sphere (§4.6: four numbers).

    Args:
        centre_mm: (x, y, z) of the centre.
        radius_mm: radius (0: a point object, §6.6).
    """

    centre_mm: Vec3
    radius_mm: float
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_mm", tuple(float(v) for v in self.centre_mm))
        if len(self.centre_mm) != 3:
            raise ValueError(f"sphere centre_mm needs [x, y, z], got {self.centre_mm}")
        _finite("sphere centre_mm", self.centre_mm)
        if not self.radius_mm >= 0 or math.isinf(self.radius_mm):
            raise ValueError(f"sphere radius_mm must be >= 0 (0: a point), got {self.radius_mm}")

    def signed_distance(self, points: npt.ArrayLike) -> FloatArray:
        """Distance to the surface, negative inside."""
        p = _points(points)
        x, y, z = self.centre_mm
        dx, dy, dz = p[..., 0] - x, p[..., 1] - y, p[..., 2] - z
        return np.asarray(np.sqrt(dx * dx + dy * dy + dz * dz) - self.radius_mm)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box."""
        c = np.asarray(self.centre_mm)
        return c - self.radius_mm, c + self.radius_mm

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """The silhouette circle."""
        return np.asarray(_circle(self.radius_mm, n) + np.asarray(self.centre_mm[:2]))


@dataclass(frozen=True)
class Cylinder:
    """A cylinder resting on the bench: upright (axis "z") or lying along X or Y.

    Args:
        centre_mm: (x, y) of the axis (upright) or of the middle of the axis (lying).
        diameter_mm: diameter.
        height_mm: length along the axis: the height when upright (``math.inf`` =
            unknown height, extends to the robot's reach), the length when lying.
        axis: "z" upright, "x" or "y" lying on the bench with its axis along X or Y.
    """

    centre_mm: tuple[float, float]
    diameter_mm: float
    height_mm: float
    axis: Axis = "z"
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_mm", tuple(float(v) for v in self.centre_mm))
        if len(self.centre_mm) != 2:
            raise ValueError(f"cylinder centre_mm needs [x, y], got {self.centre_mm}")
        _finite("cylinder centre_mm", self.centre_mm)
        _positive("cylinder diameter_mm", self.diameter_mm)
        if self.axis not in _AXES:
            raise ValueError(f"cylinder axis must be 'x', 'y' or 'z', got {self.axis!r}")
        if math.isinf(self.height_mm) and self.axis != "z":
            raise ValueError("only an upright cylinder (axis 'z') may have an unknown height")
        _positive("cylinder height_mm", self.height_mm)

    @cached_property
    def _frame(self) -> tuple[FloatArray, int, float, float]:
        """Centre of the solid (3,), axis index, radius, half-length along the axis."""
        r = self.diameter_mm / 2.0
        x, y = self.centre_mm
        if self.axis == "z":
            top = BENCH_Z_MM + self.height_mm if math.isfinite(self.height_mm) else UNKNOWN_TOP_Z_MM
            return np.array([x, y, (BENCH_Z_MM + top) / 2.0]), 2, r, (top - BENCH_Z_MM) / 2.0
        return np.array([x, y, BENCH_Z_MM + r]), _AXES[self.axis], r, self.height_mm / 2.0

    def signed_distance(self, points: npt.ArrayLike) -> FloatArray:
        """Exact signed distance: radial and axial excess combined as for a 2-D box."""
        centre, k, r, half = self._frame
        p = _points(points)
        i, j = [m for m in range(3) if m != k]
        di, dj = p[..., i] - centre[i], p[..., j] - centre[j]
        return _rect_sd(np.sqrt(di * di + dj * dj), p[..., k] - centre[k], r, half)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box."""
        centre, k, r, half = self._frame
        ext = np.full(3, r)
        ext[k] = half
        return centre - ext, centre + ext

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """A circle when upright, the rectangle length × diameter when lying."""
        centre, k, r, half = self._frame
        if k == 2:
            return _circle(r, n) + centre[:2]
        ext = np.array([half, r]) if k == 0 else np.array([r, half])
        corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        return np.asarray(centre[:2] + corners * ext)


@dataclass(frozen=True)
class Box:
    """A six-sided parallelepiped standing on the bench (§4.8c; cube, matchbox).

    Args:
        centre_mm: (x, y) of the centre of the footprint.
        size_mm: (dx, dy, dz) before the yaw; dz is the height.
        yaw_deg: rotation about Z, anticlockwise seen from above.
    """

    centre_mm: tuple[float, float]
    size_mm: Vec3
    yaw_deg: float = 0.0
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_mm", tuple(float(v) for v in self.centre_mm))
        object.__setattr__(self, "size_mm", tuple(float(v) for v in self.size_mm))
        if len(self.centre_mm) != 2:
            raise ValueError(f"box centre_mm needs [x, y], got {self.centre_mm}")
        if len(self.size_mm) != 3:
            raise ValueError(f"box size_mm needs [dx, dy, dz], got {self.size_mm}")
        _finite("box centre_mm", self.centre_mm)
        _finite("box size_mm / yaw_deg", (*self.size_mm, self.yaw_deg))
        for v in self.size_mm:
            _positive("box size_mm", v)

    @cached_property
    def _frame(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centre (3,), rotation box→world (3, 3), half-sizes (3,)."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        half = np.asarray(self.size_mm) / 2.0
        centre = np.array([*self.centre_mm, BENCH_Z_MM + half[2]])
        return centre, rot, half

    @property
    def vertices_mm(self) -> FloatArray:
        """The eight corners in world coordinates. Shape (8, 3)."""
        centre, rot, half = self._frame
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        return np.asarray(centre + (signs * half) @ rot.T)

    def signed_distance(self, points: npt.ArrayLike) -> FloatArray:
        """Exact signed distance (in the box frame)."""
        centre, rot, half = self._frame
        return _box_sd((_points(points) - centre) @ rot, half)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box of the (yawed) box."""
        v = self.vertices_mm
        return v.min(axis=0), v.max(axis=0)

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """The rotated rectangle."""
        v = self.vertices_mm[[0, 4, 6, 2], :2]
        return np.asarray(v)


@dataclass(frozen=True)
class Polyhedron:
    """A convex polyhedron given by its vertices (the static environment, §4.2, §6.6).

    Args:
        vertices_mm: (n, 3) points; the solid is their convex hull (n >= 4, not flat).
    """

    vertices_mm: tuple[Vec3, ...]
    name: str = ""

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_mm, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
            raise ValueError(f"polyhedron vertices_mm needs (n >= 4, 3) points, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("polyhedron vertices_mm must be finite")
        object.__setattr__(self, "vertices_mm", tuple(tuple(float(x) for x in row) for row in v))
        try:
            _ = self._planes
        except Exception as err:  # scipy raises QhullError for flat or degenerate input
            raise ValueError(f"polyhedron vertices_mm do not span a solid: {err}") from err

    @cached_property
    def _hull(self) -> ConvexHull:
        return ConvexHull(np.asarray(self.vertices_mm))

    @cached_property
    def _planes(self) -> tuple[FloatArray, FloatArray]:
        """Unique outward face planes: normals (F, 3), offsets (F,) with n·x + d <= 0 inside."""
        eq = self._hull.equations
        scale = float(np.ptp(np.asarray(self.vertices_mm), axis=0).max())
        key = np.round(eq / np.array([1e-9, 1e-9, 1e-9, 1e-9 * scale]))
        _, first = np.unique(key, axis=0, return_index=True)
        eq = eq[np.sort(first)]
        return eq[:, :3], eq[:, 3]

    @cached_property
    def _edges(self) -> tuple[FloatArray, FloatArray]:
        """Hull edges as start points (E, 3) and vectors (E, 3): vertex pairs sharing two faces."""
        normals, offsets = self._planes
        verts = self._hull.points[self._hull.vertices]
        scale = float(np.ptp(verts, axis=0).max())
        on = np.abs(verts @ normals.T + offsets) <= 1e-9 * scale  # (V, F)
        shared = on.astype(np.int64) @ on.T.astype(np.int64)
        i, j = np.nonzero(np.triu(shared >= 2, k=1))
        return verts[i], verts[j] - verts[i]

    def signed_distance(self, points: npt.ArrayLike) -> FloatArray:
        """Exact signed distance: depth to the nearest face inside; outside the nearest
        face (where the foot of the perpendicular lies on it), edge or vertex."""
        p = _points(points)
        normals, offsets = self._planes
        plane = p @ normals.T + offsets  # (..., F)
        inside_sd = plane.max(axis=-1)
        start, vec = self._edges
        rel = p[..., np.newaxis, :] - start  # (..., E, 3)
        t = np.clip(np.sum(rel * vec, axis=-1) / np.sum(vec * vec, axis=-1), 0.0, 1.0)
        edge = np.linalg.norm(rel - t[..., np.newaxis] * vec, axis=-1).min(axis=-1)
        # a nearest point inside a face belongs to the face of the largest plane distance
        best = np.argmax(plane, axis=-1)
        foot = p - inside_sd[..., np.newaxis] * normals[best]
        slack = 1e-9 * (1.0 + np.abs(offsets).max())
        on_face = (foot @ normals.T + offsets <= slack).all(axis=-1)
        outside = np.where(on_face, inside_sd, edge)
        return np.asarray(np.where(inside_sd <= 0.0, inside_sd, outside))

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box."""
        v = np.asarray(self.vertices_mm)
        return v.min(axis=0), v.max(axis=0)

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """The convex hull of the vertices seen from above."""
        xy = np.asarray(self.vertices_mm)[:, :2]
        hull = ConvexHull(xy)
        return np.asarray(xy[hull.vertices])


@dataclass(frozen=True)
class Slice:
    """Similar 2-D slices (§4.4, §4.7: five numbers): an annular sector standing on the bench.

    The set of points whose base angle atan2(y, x) lies in [t1_min_deg, t1_max_deg],
    whose horizontal distance from the Z axis lies in [d_min_mm, d_max_mm], and whose
    height lies between the bench and the bench + height_mm (``math.inf``: unknown).

    Args:
        t1_min_deg: smallest base angle (anticlockwise from X), in (-180, 180].
        t1_max_deg: largest base angle; t1_max - t1_min in (0, 180].
        d_min_mm: inner radius (>= 0).
        d_max_mm: outer radius.
        height_mm: height above the bench.
    """

    t1_min_deg: float
    t1_max_deg: float
    d_min_mm: float
    d_max_mm: float
    height_mm: float
    name: str = ""

    def __post_init__(self) -> None:
        _finite(
            "slice angles / radii", (self.t1_min_deg, self.t1_max_deg, self.d_min_mm, self.d_max_mm)
        )
        if not 0.0 < self.t1_max_deg - self.t1_min_deg <= 180.0:
            raise ValueError(
                f"slice needs 0 < t1_max_deg - t1_min_deg <= 180, got "
                f"[{self.t1_min_deg}, {self.t1_max_deg}]"
            )
        if not 0.0 <= self.d_min_mm < self.d_max_mm:
            raise ValueError(
                f"slice needs 0 <= d_min_mm < d_max_mm, got {self.d_min_mm}, {self.d_max_mm}"
            )
        _positive("slice height_mm", self.height_mm)

    @property
    def top_z_mm(self) -> float:
        """The top of the slice (`UNKNOWN_TOP_Z_MM` for an unknown height)."""
        return BENCH_Z_MM + self.height_mm if math.isfinite(self.height_mm) else UNKNOWN_TOP_Z_MM

    def signed_distance(self, points: npt.ArrayLike) -> FloatArray:
        """Exact signed distance to the annular sector (not convex in general).

        Inside the angular range the nearest point lies in the same vertical half-plane
        (a 2-D box in (radius, z)); outside it, on the nearer bounding half-plane.
        """
        p = _points(points)
        lo, hi = math.radians(self.t1_min_deg), math.radians(self.t1_max_deg)
        mid, half_w = (lo + hi) / 2.0, (hi - lo) / 2.0
        r = np.hypot(p[..., 0], p[..., 1])
        phi = np.arctan2(p[..., 1], p[..., 0])
        dphi = np.abs((phi - mid + np.pi) % (2.0 * np.pi) - np.pi)
        excess = np.maximum(dphi - half_w, 0.0)
        # in the half-plane at the nearest bounding angle: u along the radius, w across
        u = r * np.cos(excess)
        w = r * np.sin(excess)
        zc = (BENCH_Z_MM + self.top_z_mm) / 2.0
        zh = (self.top_z_mm - BENCH_Z_MM) / 2.0
        rc = (self.d_min_mm + self.d_max_mm) / 2.0
        rh = (self.d_max_mm - self.d_min_mm) / 2.0
        local = np.stack([u - rc, w, p[..., 2] - zc], axis=-1)
        outside = np.linalg.norm(np.maximum(np.abs(local) - np.array([rh, 0.0, zh]), 0.0), axis=-1)
        # inside: depth to the nearest of the six faces (radial faces: r·sin of the offset)
        off_lo = np.minimum((phi - lo) % (2.0 * np.pi), np.pi / 2.0)
        off_hi = np.minimum((hi - phi) % (2.0 * np.pi), np.pi / 2.0)
        depth = np.minimum.reduce(
            [
                rh - np.abs(r - rc),
                zh - np.abs(p[..., 2] - zc),
                r * np.sin(off_lo),
                r * np.sin(off_hi),
            ]
        )
        return np.asarray(np.where(outside > 0.0, outside, -np.maximum(depth, 0.0)))

    def convex_pieces(self) -> tuple[Polyhedron, ...]:
        """Convex polyhedra whose union contains the slice (computed once, see `_pieces`)."""
        return self._pieces

    @cached_property
    def _pieces(self) -> tuple[Polyhedron, ...]:
        """Convex polyhedra whose union contains the slice (outer arc circumscribed).

        Each piece spans at most `SLICE_PIECE_MAX_DEG`; it over-covers the arc by at
        most d_max·(1/cos(w/2) − 1) (0.4 mm at 380 mm), never under-covers.
        """
        span = self.t1_max_deg - self.t1_min_deg
        k = max(1, math.ceil(span / SLICE_PIECE_MAX_DEG))
        edges = np.radians(np.linspace(self.t1_min_deg, self.t1_max_deg, k + 1))
        r_out = self.d_max_mm / math.cos(math.radians(span / k) / 2.0)
        pieces = []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            m = (a + b) / 2.0
            ring = [(self.d_max_mm, a), (r_out, m), (self.d_max_mm, b)]
            ring += [(self.d_min_mm, a), (self.d_min_mm, b)] if self.d_min_mm > 0 else [(0.0, a)]
            xy = [(rad * math.cos(ang), rad * math.sin(ang)) for rad, ang in ring]
            verts = [(x, y, z) for x, y in xy for z in (BENCH_Z_MM, self.top_z_mm)]
            pieces.append(Polyhedron(tuple(verts), name=self.name))
        return tuple(pieces)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box of the convex cover."""
        v = np.concatenate([np.asarray(piece.vertices_mm) for piece in self.convex_pieces()])
        return v.min(axis=0), v.max(axis=0)

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """The annular sector outline: outer arc anticlockwise, inner arc back."""
        a = np.radians(np.linspace(self.t1_min_deg, self.t1_max_deg, max(2, n // 2)))
        outer = self.d_max_mm * np.stack([np.cos(a), np.sin(a)], axis=1)
        inner = self.d_min_mm * np.stack([np.cos(a[::-1]), np.sin(a[::-1])], axis=1)
        return np.concatenate([outer, inner])


@dataclass(frozen=True)
class HalfSpace:
    """Everything below a horizontal plane: the bench top (§6.6) as a solid.

    Args:
        z_mm: height of the plane.
    """

    z_mm: float = BENCH_Z_MM
    name: str = "bench"

    def __post_init__(self) -> None:
        _finite("half-space z_mm", (self.z_mm,))

    def signed_distance(self, points: npt.ArrayLike) -> FloatArray:
        """Height above the plane (negative below)."""
        return np.asarray(_points(points)[..., 2] - self.z_mm)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Unbounded below and sideways."""
        return np.array([-np.inf, -np.inf, -np.inf]), np.array([np.inf, np.inf, self.z_mm])

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """The bench is the background of the camera, not a silhouette: empty."""
        return np.zeros((0, 2))


Obstacle = Sphere | Cylinder | Box | Polyhedron | Slice | HalfSpace
"""Any obstacle model."""
