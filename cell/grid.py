"""The joint grid: nodes every `step_deg` from each lower limit to each upper limit inclusive.

A *unit* is the box of joint space within half a step of its node, clipped to the
joint limits (§4.5: a unit is BLOCKED if the robot meets an obstacle anywhere
inside it).  Because the straight segment between two 26-neighbour nodes lies in
the union of their two units, a chain of CLEAR neighbouring nodes is a
collision-free path.  Arrays over the grid have axes (θ1, θ2, θ3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.robot import LOWER_DEG, UPPER_DEG, as_configurations

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class JointGrid:
    """A regular grid over the three joint ranges.

    Args:
        step_deg: node spacing; must divide every joint range (150+150, 110+30, 180−90).
        lower_deg: lower joint limits.
        upper_deg: upper joint limits.
    """

    step_deg: float = 5.0
    lower_deg: tuple[float, float, float] = LOWER_DEG
    upper_deg: tuple[float, float, float] = UPPER_DEG

    def __post_init__(self) -> None:
        if not self.step_deg > 0:
            raise ValueError(f"step_deg must be > 0, got {self.step_deg}")
        for lo, hi in zip(self.lower_deg, self.upper_deg, strict=True):
            n = (hi - lo) / self.step_deg
            if hi <= lo or abs(n - round(n)) > 1e-9:
                raise ValueError(
                    f"step {self.step_deg}° does not divide the joint range [{lo}, {hi}]"
                )

    @property
    def shape(self) -> tuple[int, int, int]:
        """Nodes per joint, e.g. (61, 29, 19) at 5°."""
        s = tuple(
            int(round((hi - lo) / self.step_deg)) + 1
            for lo, hi in zip(self.lower_deg, self.upper_deg, strict=True)
        )
        return (s[0], s[1], s[2])

    @property
    def size(self) -> int:
        """Total number of nodes (33,611 at 5°)."""
        a, b, c = self.shape
        return a * b * c

    def axis_deg(self, axis: int) -> npt.NDArray[np.float64]:
        """Node angles of one joint, lower limit first."""
        return self.lower_deg[axis] + self.step_deg * np.arange(self.shape[axis], dtype=np.float64)

    def angles(self, index: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Node indices (n, 3) → angles in degrees (n, 3)."""
        idx = np.asarray(index, dtype=np.float64).reshape(-1, 3)
        return np.asarray(self.lower_deg) + self.step_deg * idx

    def nearest(self, q_deg: npt.ArrayLike) -> IntArray:
        """Configurations (n, 3) in degrees → index of the nearest node, clipped into the grid."""
        q = as_configurations(q_deg)
        idx = np.rint((q - np.asarray(self.lower_deg)) / self.step_deg).astype(np.int64)
        return np.asarray(np.clip(idx, 0, np.asarray(self.shape) - 1))

    def flat(self, index: npt.ArrayLike) -> IntArray:
        """Node indices (n, 3) → flat C-order indices (n,)."""
        idx = np.asarray(index, dtype=np.int64).reshape(-1, 3)
        return np.asarray(np.ravel_multi_index(tuple(idx.T), self.shape), dtype=np.int64)

    def unit_bounds(
        self, index: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The units of nodes (n, 3): lower and upper corners in degrees, clipped to the limits."""
        centre = self.angles(index)
        half = self.step_deg / 2.0
        lo = np.maximum(centre - half, np.asarray(self.lower_deg))
        hi = np.minimum(centre + half, np.asarray(self.upper_deg))
        return lo, hi

    def empty(self) -> BoolArray:
        """An all-CLEAR boolean array of the grid's shape."""
        return np.zeros(self.shape, dtype=np.bool_)

    def pack(self, blocked: BoolArray) -> bytes:
        """The compact wire form: one bit per node, C order, MSB first (numpy.packbits)."""
        b = np.asarray(blocked, dtype=np.bool_)
        if b.shape != self.shape:
            raise ValueError(f"blocked array has shape {b.shape}, grid is {self.shape}")
        return np.packbits(b.ravel()).tobytes()


_T_EPS = 5e-10
"""Where a unit is read after each boundary crossing, in segment parameter t: a piece shorter
than 2·_T_EPS (rounding between crossings that coincide at an edge or corner of units) lies on
the shared boundary, which belongs to the closed units on both sides."""


def segments_clear(
    blocked: BoolArray, grid: JointGrid, a_deg: npt.ArrayLike, b_deg: npt.ArrayLike
) -> BoolArray:
    """Whether each straight joint-space segment a → b crosses only CLEAR units.

    Every unit the segment passes through is visited exactly: the segment starts in one unit
    and enters a new one wherever it crosses a unit boundary (half a step from a node) in any
    joint; the unit just after each crossing (at t + `_T_EPS`) is the one the next piece lies
    in.  No sort is needed, so all the segments of a batch are checked in a few numpy calls.
    A point on a boundary belongs to the (closed) units on both sides, so if the pieces'
    units are CLEAR, the whole segment is.

    Args:
        blocked: BLOCKED units of `grid`.
        grid: the joint grid.
        a_deg: segment starts (m, 3) or (3,).
        b_deg: segment ends, same shape.

    Returns:
        (m,) bool.  Segments leaving the joint limits are not clear.
    """
    lo = np.asarray(grid.lower_deg)
    hi = np.asarray(grid.upper_deg)
    a = np.asarray(a_deg, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b_deg, dtype=np.float64).reshape(-1, 3)
    m = len(a)
    inside = np.all(
        (a >= lo - 1e-9) & (a <= hi + 1e-9) & (b >= lo - 1e-9) & (b <= hi + 1e-9), axis=1
    )
    ua = (a - lo) / grid.step_deg
    d = (b - lo) / grid.step_deg - ua
    u_min = np.minimum(ua, ua + d)
    first = np.ceil(u_min - 0.5)
    moving = np.abs(d) > 1e-12
    count = np.where(moving, np.maximum(np.floor(u_min + np.abs(d) - 0.5) - first + 1, 0), 0)
    count = count.astype(np.int64).ravel()  # (m·3,) crossings per segment and joint
    seg_all = np.arange(m)
    t_all = np.full(m, _T_EPS)
    total = int(count.sum())
    if total:
        flat = np.repeat(np.arange(3 * m), count)  # segment·3 + joint of each crossing
        k = first.ravel()[flat] + (np.arange(total) - (np.cumsum(count) - count)[flat]) + 0.5
        step = d.ravel()[flat]
        t = (k - ua.ravel()[flat]) / step + _T_EPS
        keep = t < 1.0 - _T_EPS  # a crossing at the very end starts no piece
        flat, k, step = flat[keep], k[keep], step[keep]
        seg_all = np.concatenate([seg_all, flat // 3])
        t_all = np.concatenate([t_all, t[keep]])
    pts = ua[seg_all] + np.minimum(t_all, 1.0)[:, np.newaxis] * d[seg_all]
    idx = np.rint(pts).astype(np.int64)
    # A start on a boundary lies in the unit it moves into (same reason as below).
    edge = moving & (np.abs(ua - np.floor(ua) - 0.5) < 1e-12)
    idx[:m] = np.where(edge, np.rint(ua + np.where(d > 0, 0.5, -0.5)), idx[:m])
    if total:
        # The crossing joint enters the unit beyond the boundary, even if t + _T_EPS does
        # not move it off the boundary in floating point (a very slow joint).
        idx[m + np.arange(len(k)), flat % 3] = (k + np.where(step > 0, 0.5, -0.5)).astype(np.int64)
    idx = np.clip(idx, 0, np.asarray(grid.shape) - 1)
    hit = blocked[idx[:, 0], idx[:, 1], idx[:, 2]]
    hits = np.bincount(seg_all[hit], minlength=m) > 0
    return np.asarray(inside & ~hits)


DEFAULT_GRID = JointGrid()
"""The 5° grid of §6.4 (immutable, so safe as a default argument)."""
