"""Post-processing of a grid path (§6.4) and the controller's intermediate configurations (§6.5).

Every step here only ever replaces a piece of path by straight joint-space segments that
are checked CLEAR on the grid, so it can never make a path invalid; a straight segment is
never longer than the piece it replaces (both costs are norms of the joint displacement:
triangle inequality), and a moved via point is kept only if it lowers the cost, so no step
can make a path longer.

* `merge_diagonals`: the §6.4 diagonal routine — drop a node when its two neighbours on the
  path are themselves 26-neighbours (one diagonal move instead of two single-joint moves).
* `remove_constant_steps`: the §6.4 routine that removes the nodes inside runs of constant
  joint motion.
* `segments_clear` (now in `cell.grid`, shared with the controller's own locus check): exact
  unit traversal of many straight segments in a few numpy calls.
* `string_pull`: shortcutting (Dupont 1988 as in §6.4): from each kept point, jump to the
  farthest later point that is joined to it by a CLEAR straight segment.
  `cheapest_subsequence` checks every pair of points at once and keeps the cheapest CLEAR
  sub-sequence; `shortcut` then optimises the via points on the continuous path (corner
  cuts, pulls towards the chord, partial shortcuts between random points on the path).
* `intermediate`: §6.5 — configurations close together along each segment, so the
  controller's own interpolation cannot stray from the checked segment.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from cell.grid import JointGrid, segments_clear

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


def cheapest_subsequence(
    path_deg: npt.ArrayLike,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
) -> FloatArray:
    """The cheapest sub-sequence of the points whose straight segments are all CLEAR.

    Every pair of points is checked in one `segments_clear` call, then a shortest path over
    that visibility graph (points in path order, so a forward scan) picks the sub-sequence:
    never worse than greedy string pulling, which is one of the candidates.

    Args:
        path_deg: a valid path (n, 3): every consecutive segment CLEAR on the grid.
        norm: cost of straight moves, (n, 3) displacements → (n,) (`CostModel.norm`).
    """
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    if n < 3:
        return p.copy()
    i, j = np.triu_indices(n, 1)
    clear = j == i + 1  # valid input: its own segments need no check
    clear[~clear] = segments_clear(blocked, grid, p[i[~clear]], p[j[~clear]])
    w = np.full((n, n), np.inf)
    w[i[clear], j[clear]] = norm(p[j[clear]] - p[i[clear]])
    best = np.full(n, np.inf)
    best[0] = 0.0
    prev = np.zeros(n, dtype=np.int64)
    for k in range(1, n):
        c = best[:k] + w[:k, k]
        prev[k] = int(np.argmin(c))
        best[k] = c[prev[k]]
    chain = [n - 1]
    while chain[-1] != 0:
        chain.append(int(prev[chain[-1]]))
    return p[chain[::-1]]


def shortcut(
    path_deg: npt.ArrayLike,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
    rounds: int = 6,
    tries: int = 64,
    seed: int = 0,
) -> FloatArray:
    """Shortcutting on the continuous path, not only at its points.

    First the cheapest CLEAR sub-sequence of the points (`cheapest_subsequence`, after a
    greedy `string_pull` when the input is long), then local optimisation of the via points
    (`_local`: cut each corner between points on its two segments, or move the vertex
    towards the chord of its neighbours, then the sub-sequence search again, while the cost
    falls), then seeded partial shortcuts between random points of the path
    (`_partial_shortcuts`) and the local optimisation once more.  Every change replaces a
    piece of path by straight CLEAR segments and is kept only if it lowers the cost, so the
    result is never longer than the input and every segment stays CLEAR.

    Args:
        norm: cost of straight moves, (n, 3) displacements → (n,) (`CostModel.norm`).
        rounds: at most this many rounds of each local optimisation.
        tries: partial shortcut candidates per round (checked in one call).
        seed: of the partial shortcuts' random points.
    """
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    if len(p) > _DP_MAX_POINTS:
        p = string_pull(p, blocked, grid)
    best = _local(cheapest_subsequence(p, blocked, grid, norm), blocked, grid, norm, rounds)
    if len(best) < 3:
        return best  # a straight segment cannot shorten
    cand = _partial_shortcuts(best, blocked, grid, norm, tries, seed)
    if _cost(cand, norm) < _cost(best, norm) - 1e-6:
        best = _local(cand, blocked, grid, norm, rounds)
    return best


def _local(
    best: FloatArray,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
    rounds: int,
) -> FloatArray:
    """`_refine` then `cheapest_subsequence`, while the cost falls (at most `rounds` times)."""
    best_cost = _cost(best, norm)
    for _ in range(rounds):
        if len(best) < 3:
            break
        cand = cheapest_subsequence(_refine(best, blocked, grid, norm), blocked, grid, norm)
        c = _cost(cand, norm)
        if c >= best_cost - 1e-6:
            break
        best, best_cost = cand, c
    return best


def _partial_shortcuts(
    best: FloatArray,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
    tries: int,
    seed: int,
    rounds: int = 12,
) -> FloatArray:
    """Rounds of shortcuts between random points anywhere on the path, as OMPL's
    PathSimplifier does, but `tries` candidates checked at once; seeded (reproducible).
    Each round takes the CLEAR candidate with the largest gain; two rounds without one stop."""
    rng = np.random.default_rng(seed)
    misses = 0
    for _ in range(rounds):
        if len(best) < 3 or misses >= 2:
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
    return best


_DP_MAX_POINTS = 48
"""Above this, greedy string pulling thins the points before the all-pairs check (n² segments)."""

_CUT_FRACTIONS = np.array([0.9, 0.7, 0.5, 0.3, 0.15, 0.05])
"""Where corner cuts leave and rejoin a vertex's two segments (fraction from the vertex)."""

_PULL_FRACTIONS = np.array([1.0, 0.6, 0.3, 0.1])
"""How far a vertex moves towards the middle of its neighbours' chord."""


def _cost(p: FloatArray, norm: Callable[[FloatArray], FloatArray]) -> float:
    return float(norm(np.diff(p, axis=0)).sum()) if len(p) > 1 else 0.0


def _refine(
    path: FloatArray,
    blocked: BoolArray,
    grid: JointGrid,
    norm: Callable[[FloatArray], FloatArray],
) -> FloatArray:
    """One round of local moves of the interior vertices, all candidates checked at once.

    For vertex v between a and b: a corner cut replaces v by a' on a–v and b' on v–b
    (fractions `_CUT_FRACTIONS` from v, all pairs); a pull replaces v by a point towards the
    middle of a–b (`_PULL_FRACTIONS`).  Each vertex takes its best CLEAR candidate that
    lowers the cost; only every other vertex moves (alternately odd and even ones, chosen by
    the larger total gain), so no two moves share a segment and the gains add up.
    """
    a, v, b = path[:-2], path[1:-1], path[2:]
    m = len(v)
    f = _CUT_FRACTIONS
    # corner cuts: (m, f, f) pairs of points
    ca = v[:, None, :] + f[None, :, None] * (a - v)[:, None, :]  # (m, f, 3)
    cb = v[:, None, :] + f[None, :, None] * (b - v)[:, None, :]
    old = norm(v - a) + norm(b - v)
    na = norm((ca - a[:, None]).reshape(-1, 3)).reshape(m, -1)
    nb = norm((b[:, None] - cb).reshape(-1, 3)).reshape(m, -1)
    cut_from = np.broadcast_to(ca[:, :, None, :], (m, len(f), len(f), 3)).reshape(m, -1, 3)
    cut_to = np.broadcast_to(cb[:, None, :, :], (m, len(f), len(f), 3)).reshape(m, -1, 3)
    cut_new = (
        na[:, :, None]
        + nb[:, None, :]
        + norm((cut_to - cut_from).reshape(-1, 3)).reshape(m, len(f), len(f))
    ).reshape(m, -1)
    # pulls: one point each
    pull = v[:, None, :] + _PULL_FRACTIONS[None, :, None] * ((a + b) / 2 - v)[:, None, :]
    pull_new = (
        norm((pull - a[:, None]).reshape(-1, 3)) + norm((b[:, None] - pull).reshape(-1, 3))
    ).reshape(m, -1)
    gain = old[:, None] - np.concatenate([cut_new, pull_new], axis=1)  # (m, c)
    n_cut = cut_new.shape[1]
    ok = gain > 1e-6
    vi, ci = np.nonzero(ok)
    if vi.size == 0:
        return path
    is_cut = ci < n_cut
    # segments to check: cut → a'–b'; pull → a–p and p–b
    cvi, cci = vi[is_cut], ci[is_cut]
    pvi, pci = vi[~is_cut], ci[~is_cut] - n_cut
    pp = pull[pvi, pci]
    starts = np.vstack([cut_from[cvi, cci], a[pvi], pp])
    ends = np.vstack([cut_to[cvi, cci], pp, b[pvi]])
    clear = segments_clear(blocked, grid, starts, ends)
    nc, npl = len(cvi), len(pvi)
    good = np.empty(len(vi), dtype=np.bool_)
    good[is_cut] = clear[:nc]
    good[~is_cut] = clear[nc : nc + npl] & clear[nc + npl :]
    score = np.full(gain.shape, -np.inf)
    score[vi[good], ci[good]] = gain[vi[good], ci[good]]
    choice = np.argmax(score, axis=1)
    best_gain = np.where(np.isfinite(score.max(axis=1)), score.max(axis=1), 0.0)
    parity = 0 if best_gain[0::2].sum() >= best_gain[1::2].sum() else 1
    out = [path[0]]
    for i in range(m):
        if i % 2 == parity and best_gain[i] > 0:
            c = int(choice[i])
            if c < n_cut:
                out += [cut_from[i, c], cut_to[i, c]]
            else:
                out.append(pull[i, c - n_cut])
        else:
            out.append(v[i])
    out.append(path[-1])
    return np.vstack(out)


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
