"""Post-processing of a grid path (§6.4) and the controller's intermediate configurations (§6.5).

Every step here only ever replaces a piece of path by a straight joint-space segment that
is checked CLEAR on the grid, so it can never make a path invalid; and because both costs
are norms of the joint displacement, a straight segment is never longer than the piece it
replaces (triangle inequality), so it can never make a path longer.

* `merge_diagonals`: the §6.4 diagonal routine — drop a node when its two neighbours on the
  path are themselves 26-neighbours (one diagonal move instead of two single-joint moves).
* `remove_constant_steps`: the §6.4 routine that removes the nodes inside runs of constant
  joint motion.
* `string_pull`: shortcutting (Dupont 1988 as in §6.4): from each kept point, jump to the
  farthest later point that is joined to it by a CLEAR straight segment; `shortcut` repeats
  it on the path resampled every node step, alternating direction, while the cost falls.
* `intermediate`: §6.5 — configurations close together along each segment, so the
  controller's own interpolation cannot stray from the checked segment.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from cell.grid import JointGrid

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def merge_diagonals(path_idx: npt.ArrayLike) -> IntArray:
    """Drop every node whose predecessor and successor (on the kept path) are 26-neighbours.

    Args:
        path_idx: node indices (n, 3), consecutive nodes 26-neighbours.

    Returns:
        The kept nodes, first and last always kept.
    """
    p = np.asarray(path_idx, dtype=np.int64).reshape(-1, 3)
    if len(p) < 3:
        return p.copy()
    keep = [0]
    for i in range(1, len(p) - 1):
        # A move between two CLEAR 26-neighbours is CLEAR (cell/grid.py), so i can go
        # when the last kept node reaches i + 1 in one move.
        if np.abs(p[i + 1] - p[keep[-1]]).max() > 1:
            keep.append(i)
    keep.append(len(p) - 1)
    return p[keep]


def remove_constant_steps(path: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Remove the nodes inside runs where every joint keeps the same step (§6.4)."""
    p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        return p.copy()
    d = np.diff(p, axis=0)
    inner_changes = np.any(np.abs(d[1:] - d[:-1]) > 1e-9, axis=1)
    keep = np.concatenate([[True], inner_changes, [True]])
    return np.asarray(p[keep])


def segments_clear(
    blocked: BoolArray, grid: JointGrid, a_deg: npt.ArrayLike, b_deg: npt.ArrayLike
) -> BoolArray:
    """Whether each straight joint-space segment a → b crosses only CLEAR units.

    Every unit the segment passes through is visited exactly: the segment is cut where it
    crosses a unit boundary (half a step from a node) in any joint, and the middle of each
    piece names the one unit that piece lies in.  A point on a boundary belongs to the
    (closed) units on both sides, so if the pieces' units are CLEAR, the whole segment is.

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
    ub = (b - lo) / grid.step_deg
    d = ub - ua
    seg_ids = [np.arange(m), np.arange(m)]
    ts = [np.zeros(m), np.ones(m)]
    for j in range(3):
        first = np.ceil(np.minimum(ua[:, j], ub[:, j]) - 0.5)
        last = np.floor(np.maximum(ua[:, j], ub[:, j]) - 0.5)
        moving = np.abs(d[:, j]) > 1e-12
        count = np.where(moving, np.maximum(last - first + 1, 0), 0).astype(np.int64)
        total = int(count.sum())
        if total == 0:
            continue
        seg = np.repeat(np.arange(m), count)
        start = np.cumsum(count) - count
        k = first[seg] + (np.arange(total) - start[seg]) + 0.5
        seg_ids.append(seg)
        ts.append((k - ua[seg, j]) / d[seg, j])
    seg_all = np.concatenate(seg_ids)
    t_all = np.clip(np.concatenate(ts), 0.0, 1.0)
    order = np.lexsort((t_all, seg_all))
    seg_all, t_all = seg_all[order], t_all[order]
    # Pieces shorter than 1e-9 are rounding between crossings that coincide (a segment
    # through an edge or corner of units): those points lie on the shared boundary.
    same = (seg_all[1:] == seg_all[:-1]) & (t_all[1:] - t_all[:-1] > 1e-9)
    mid_seg = seg_all[1:][same]
    mid_t = 0.5 * (t_all[1:][same] + t_all[:-1][same])
    pts = ua[mid_seg] + mid_t[:, np.newaxis] * d[mid_seg]
    idx = np.clip(np.rint(pts).astype(np.int64), 0, np.asarray(grid.shape) - 1)
    hit = blocked[idx[:, 0], idx[:, 1], idx[:, 2]]
    hits = np.bincount(mid_seg[hit], minlength=m) > 0
    # A zero-length segment has no pieces: its one point's unit decides.
    end_idx = grid.nearest(a)
    hits |= blocked[end_idx[:, 0], end_idx[:, 1], end_idx[:, 2]]
    return np.asarray(inside & ~hits)


def string_pull(path_deg: npt.ArrayLike, blocked: BoolArray, grid: JointGrid) -> FloatArray:
    """Greedy shortcutting: from each kept point jump to the farthest point reachable straight.

    Args:
        path_deg: a valid path (n, 3): every consecutive segment CLEAR on the grid.

    Returns:
        A sub-sequence of the points, first and last kept; every segment CLEAR.
    """
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        return p.copy()
    keep = [0]
    i = 0
    n = len(p)
    while i < n - 1:
        clear = segments_clear(blocked, grid, np.broadcast_to(p[i], (n - i - 1, 3)), p[i + 1 :])
        reach = np.flatnonzero(clear)
        # The next point is reachable on a valid input; fall back to it if rounding says no.
        i = i + 1 + (int(reach[-1]) if reach.size else 0)
        keep.append(i)
    return p[keep]


def shortcut(
    path_deg: npt.ArrayLike,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
    passes: int = 3,
    rounds: int = 12,
    tries: int = 64,
    seed: int = 0,
) -> FloatArray:
    """String pulling that may also cut from and to the middle of segments.

    First `string_pull`, then passes on the path resampled one node step apart (alternating
    direction), then rounds of partial shortcuts between random points on the path (as
    OMPL's PathSimplifier does, but `tries` candidates checked at once; seeded, so the
    result is reproducible).  Each step is kept only if it lowers the cost, so the result
    is never longer than a plain `string_pull` and every segment stays CLEAR.

    Args:
        norm: cost of straight moves, (n, 3) displacements → (n,) (`CostModel.norm`).
    """

    def cost(p: FloatArray) -> float:
        return float(norm(np.diff(p, axis=0)).sum()) if len(p) > 1 else 0.0

    best = string_pull(path_deg, blocked, grid)
    best_cost = cost(best)
    for k in range(passes):
        dense, _ = intermediate(best, grid.step_deg)
        cand = (
            string_pull(dense, blocked, grid)
            if k % 2
            else string_pull(dense[::-1], blocked, grid)[::-1]
        )
        c = cost(cand)
        if c >= best_cost - 1e-9:
            break
        best, best_cost = np.ascontiguousarray(cand), c
    rng = np.random.default_rng(seed)
    misses = 0
    for _ in range(rounds):
        if (
            len(best) < 3 or misses >= 2
        ):  # a straight segment cannot shorten; or nothing left to gain
            break
        seg_cost = norm(np.diff(best, axis=0))
        cum = np.concatenate([[0.0], np.cumsum(seg_cost)])
        if cum[-1] <= 0:
            break
        s = np.sort(rng.uniform(0.0, cum[-1], size=(tries, 2)), axis=1)
        seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(best) - 2)
        frac = np.where(seg_cost[seg] > 0, (s - cum[seg]) / np.maximum(seg_cost[seg], 1e-300), 0.0)
        pts = best[seg] + frac[..., np.newaxis] * (best[seg + 1] - best[seg])
        gain = (s[:, 1] - s[:, 0]) - norm(pts[:, 1] - pts[:, 0])
        ok = (seg[:, 1] > seg[:, 0]) & (gain > 1e-6)
        if ok.any():
            ok[ok] = segments_clear(blocked, grid, pts[ok, 0], pts[ok, 1])
        if not ok.any():
            misses += 1
            continue
        misses = 0
        i = int(np.flatnonzero(ok)[np.argmax(gain[ok])])
        a, b = seg[i]
        best = np.vstack([best[: a + 1], pts[i, 0], pts[i, 1], best[b + 1 :]])
        keep = np.concatenate([[True], np.any(np.abs(np.diff(best, axis=0)) > 1e-9, axis=1)])
        best = best[keep]
        best_cost = cost(best)
    return _pull_vertices(best, blocked, grid, norm)


def _pull_vertices(
    path: FloatArray,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
    rounds: int = 4,
) -> FloatArray:
    """Move each interior vertex part of the way towards the chord of its neighbours, where
    both new segments stay CLEAR and the cost falls (all vertices and fractions at once)."""
    fractions = np.array([1.0, 0.75, 0.5, 0.25, 0.1])
    p = path.copy()
    for _ in range(rounds):
        if len(p) < 3:
            break
        a, v, b = p[:-2], p[1:-1], p[2:]
        target = (a + b) / 2
        cand = v[:, None, :] + fractions[None, :, None] * (target - v)[:, None, :]  # (m, f, 3)
        m, f = cand.shape[:2]
        old = norm(v - a) + norm(b - v)
        new = (
            norm((cand - a[:, None]).reshape(-1, 3)) + norm((b[:, None] - cand).reshape(-1, 3))
        ).reshape(m, f)
        gain = old[:, None] - new
        flat = cand.reshape(-1, 3)
        ok = gain.ravel() > 1e-6
        if ok.any():
            aa = np.repeat(a, f, axis=0)[ok]
            bb = np.repeat(b, f, axis=0)[ok]
            ok[ok] = segments_clear(blocked, grid, aa, flat[ok]) & segments_clear(
                blocked, grid, flat[ok], bb
            )
        ok = ok.reshape(m, f)
        if not ok.any():
            break
        # Odd and even vertices take turns, so two neighbours never move against each other.
        changed = False
        for parity in (0, 1):
            for i in range(parity, m, 2):
                if ok[i].any():
                    j = int(np.argmax(np.where(ok[i], gain[i], -np.inf)))
                    p[i + 1] = cand[i, j]
                    changed = True
            if parity == 0 and changed:
                break  # re-evaluate with the moved vertices before the odd ones move
        if not changed:
            break
    return p


def intermediate(
    path_deg: npt.ArrayLike, max_step_deg: float
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Configurations along each segment so that no joint moves more than `max_step_deg` (§6.5).

    Returns:
        (points (m, 3), index into the points of each original via point).
    """
    if not max_step_deg > 0:
        raise ValueError(f"max_step_deg must be > 0, got {max_step_deg}")
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return p.copy(), np.arange(len(p), dtype=np.int64)
    d = np.diff(p, axis=0)
    pieces = np.maximum(np.ceil(np.abs(d).max(axis=1) / max_step_deg - 1e-9), 1).astype(np.int64)
    seg = np.repeat(np.arange(len(d)), pieces)
    start = np.cumsum(pieces) - pieces
    frac = (np.arange(int(pieces.sum())) - start[seg] + 1) / pieces[seg]
    pts = np.vstack([p[:1], p[seg] + frac[:, np.newaxis] * d[seg]])
    via = np.concatenate([[0], np.cumsum(pieces)])
    return pts, via.astype(np.int64)
