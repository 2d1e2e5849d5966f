"""The global Path Planner (§6.4): optimal search on the 3-D joint grid with 26-neighbour moves.

The dissertation searched the 6 face neighbours and merged diagonals afterwards; we
search all 26 (6 + 12 + 8) directly, because optimality then holds for diagonal moves too.

Costs (both are norms of the joint displacement, so the matching heuristic is consistent):

* ``Metric.L1``: total joint movement Σ|Δθj| in degrees (§1.6: "distance was initially the
  total movement of both joints").
* ``Metric.TIME``: the largest joint move weighted by the joint speeds, max |Δθj| / vj, in
  seconds (§6.2: "distance was the largest difference of the two joints", generalised to
  joints of different speeds).

The search is a *vectorised, bucketed label-correcting A\\**: every iteration expands a
whole batch of open nodes with numpy (26 neighbours at once), keyed first by f = g + h and
then by h (so that the plateau of equal f in open space is crossed goal-first instead of
being flooded).  A node improved after its expansion is simply re-opened, so the order of
expansion affects speed only, never the result; the search stops when no open node can
lead to a cheaper GOAL (min f ≥ g(GOAL)).  It is resolution-complete: "no path" is
returned only after every CLEAR node reachable from START was expanded.

A Python-loop A* needs seconds at 1° (3.86 M nodes); csgraph needs a 100 M-edge matrix.
This runs in milliseconds at 5° and well under a second at 1° (bench/planner_bench.py).
"""

from __future__ import annotations

import heapq
import itertools
import threading
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from scipy import ndimage

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

STENCIL: IntArray = np.array(
    [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)], dtype=np.int64
)
"""The 26 neighbour moves in node steps (6 faces, 12 edges, 8 corners)."""

_TABLE_MAX_NODES = 400_000
"""Grids up to this many (padded) nodes get h tabulated per query (~0.1 ms at 5°; 1° has 4 M)."""

_KEY_SPAN = 1 << 24
"""Secondary-key range of the bucket key (h buckets); far above any grid's h in steps."""


class Metric(StrEnum):
    """The path cost the search minimises."""

    L1 = "l1"
    TIME = "time"


@dataclass(frozen=True, slots=True)
class CostModel:
    """A metric with the joint speeds that the TIME metric weights moves by.

    Args:
        metric: which norm of the joint displacement is the cost.
        speed_deg_s: joint speeds (base, shoulder, elbow) for ``Metric.TIME``.
    """

    metric: Metric = Metric.L1
    speed_deg_s: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if min(self.speed_deg_s) <= 0:
            raise ValueError(f"joint speeds must be > 0, got {self.speed_deg_s}")

    def norm(self, delta_deg: npt.ArrayLike) -> FloatArray:
        """Cost of straight moves by `delta_deg` (n, 3) → (n,)."""
        d = np.abs(np.asarray(delta_deg, dtype=np.float64).reshape(-1, 3))
        if self.metric is Metric.L1:
            return np.asarray(d.sum(axis=1))
        return np.asarray((d / np.asarray(self.speed_deg_s)).max(axis=1))

    def path_cost(self, path_deg: npt.ArrayLike) -> float:
        """Cost of a polyline of configurations (n, 3)."""
        p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
        return float(self.norm(np.diff(p, axis=0)).sum()) if len(p) > 1 else 0.0


def l1_deg(path_deg: npt.ArrayLike) -> float:
    """Total joint movement of a polyline, degrees (§1.6)."""
    return CostModel(Metric.L1).path_cost(path_deg)


def max_joint_deg(path_deg: npt.ArrayLike) -> float:
    """Σ over segments of the largest joint move, degrees (§6.2, equal joint speeds)."""
    return CostModel(Metric.TIME).path_cost(path_deg)


class NoPath(Exception):
    """No CLEAR path exists on the grid; `reason` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


@dataclass(frozen=True, slots=True)
class SearchResult:
    """An optimal node path.

    Args:
        path_idx: node indices (n, 3), START first, GOAL last, consecutive nodes 26-neighbours.
        cost: its cost under the search's metric (degrees for L1, seconds for TIME).
        expanded: node expansions performed (re-expansions included).
        iterations: vectorised batches.
    """

    path_idx: IntArray
    cost: float
    expanded: int
    iterations: int


_WORKSPACES: dict[int, list[tuple[FloatArray, IntArray, IntArray]]] = {}
_WORKSPACE_LOCK = threading.Lock()


def _take_workspace(size: int) -> tuple[FloatArray, IntArray, IntArray]:
    """Cost and parent arrays of `size`, all inf / -1, and a scratch array for `_dedupe`.

    Allocating and first touching 2 × 4 M entries costs ~150 ms at 1°, more than a search;
    a search resets what it wrote and returns them, so a new world model reuses them.
    """
    with _WORKSPACE_LOCK:
        pool = _WORKSPACES.setdefault(size, [])
        if pool:
            return pool.pop()
    return np.full(size, np.inf), np.full(size, -1, dtype=np.int64), np.zeros(size, np.int64)


def _give_workspace(g: FloatArray, parent: IntArray, stamp: IntArray) -> None:
    with _WORKSPACE_LOCK:
        _WORKSPACES.setdefault(g.size, []).append((g, parent, stamp))


class GridSearch:
    """The search over one world model's grid; reuses its work arrays across queries.

    Build one per world model (the BLOCKED array is copied once into a padded form) and
    call `search` for each START → GOAL leg; re-planning many legs then costs no
    re-allocation of the 4 M-entry cost arrays at 1°.

    Args:
        blocked: BLOCKED units, axes (θ1, θ2, θ3).
        step_deg: node spacing, to express costs in degrees or seconds.
        cost: the metric (default L1).
        h_band: width of the secondary (heuristic) bucket key in node steps; wider buckets
            mean bigger numpy batches and fewer iterations.  Default: 10 (best at 1°) on
            grids above `_TABLE_MAX_NODES`; none (a bucket is a whole f level) on smaller
            grids, where flooding a plateau of equal f is cheaper than more numpy rounds
            (bench at 5°: worst query 14 → 6 ms, the median unchanged).
        min_batch: after `merge_after` iterations, a batch smaller than this takes in
            further buckets of at most `f_slack` f levels above the lowest (measured at 1°:
            the worst query fell from 1.2 s to 0.17 s, easy ones keep their speed).
        component_check_after: after this many expansions, label the CLEAR components once
            (scipy.ndimage.label, 26-connected) so that an enclosed GOAL is reported at once
            instead of after flooding every reachable node.
    """

    def __init__(
        self,
        blocked: BoolArray,
        step_deg: float,
        cost: CostModel | None = None,
        h_band: float | None = None,
        component_check_after: int = 50_000,
        min_batch: int = 128,
        f_slack: int = 2,
        merge_after: int = 100,
    ) -> None:
        b = np.asarray(blocked, dtype=np.bool_)
        if b.ndim != 3:
            raise ValueError(f"blocked must be a 3-D grid array, got shape {b.shape}")
        if not step_deg > 0:
            raise ValueError(f"step_deg must be > 0, got {step_deg}")
        self.blocked = b
        self.step_deg = float(step_deg)
        self.cost = cost or CostModel()
        self.shape = np.asarray(b.shape, dtype=np.int64)
        free = np.zeros(tuple(self.shape + 2), dtype=np.bool_)  # BLOCKED border: no bounds checks
        free[1:-1, 1:-1, 1:-1] = ~b
        self._pshape = free.shape
        self._strides = np.array([free.shape[1] * free.shape[2], free.shape[2], 1], dtype=np.int64)
        self._offsets = STENCIL @ self._strides
        self._move_cost = self.cost.norm(STENCIL * self.step_deg)
        self._free = free.ravel()
        self._f_width = float(self._move_cost.min())
        axis_moves = self.cost.norm(np.eye(3) * self.step_deg)
        if h_band is None:
            h_band = 10.0 if self._free.size > _TABLE_MAX_NODES else np.inf
        self._h_width = h_band * float(axis_moves.min())
        self._eps = 1e-9 * float(self._move_cost.max())
        self._component_check_after = component_check_after
        self._min_batch = min_batch
        self._f_slack = f_slack
        self._merge_after = merge_after
        self._labels: npt.NDArray[np.int32] | None = None

    def _check_node(self, name: str, node: IntArray) -> None:
        if np.any(node < 0) or np.any(node >= self.shape):
            raise NoPath(
                f"{name} node {tuple(node.tolist())} is outside the grid "
                f"{tuple(self.shape.tolist())}"
            )
        if self.blocked[tuple(node)]:
            raise NoPath(f"{name} node {tuple(node.tolist())} is BLOCKED")

    def _check_components(self, s3: IntArray, g3: IntArray) -> None:
        if self._labels is None:
            labels, _ = ndimage.label(~self.blocked, structure=np.ones((3, 3, 3), dtype=np.bool_))
            self._labels = np.asarray(labels, dtype=np.int32)
        ls, lg = self._labels[tuple(s3)], self._labels[tuple(g3)]
        if ls != lg:
            size = int(np.count_nonzero(self._labels == lg))
            raise NoPath(
                f"GOAL node {tuple(g3.tolist())} lies in a CLEAR region of {size} nodes "
                "enclosed by "
                f"BLOCKED units, not connected to START node {tuple(s3.tolist())}"
            )

    def search(self, start_idx: npt.ArrayLike, goal_idx: npt.ArrayLike) -> SearchResult:
        """Find a cheapest chain of CLEAR 26-neighbour nodes from START to GOAL.

        Args:
            start_idx: START node index (3,).
            goal_idx: GOAL node index (3,).

        Raises:
            NoPath: START or GOAL BLOCKED or outside the grid, or GOAL not reachable.
        """
        s3 = np.asarray(start_idx, dtype=np.int64).reshape(3)
        g3 = np.asarray(goal_idx, dtype=np.int64).reshape(3)
        self._check_node("START", s3)
        self._check_node("GOAL", g3)
        start = int((s3 + 1) @ self._strides)
        goal = int((g3 + 1) @ self._strides)
        touched: list[IntArray] = [np.array([start], dtype=np.int64)]
        g, parent, stamp = _take_workspace(self._free.size)
        try:
            return self._run(start, goal, s3, g3, touched, g, parent, stamp)
        finally:
            for t in touched:  # reset only what this query wrote, then hand the arrays back
                g[t] = np.inf
                parent[t] = -1
            _give_workspace(g, parent, stamp)

    def _run(
        self,
        start: int,
        goal: int,
        s3: IntArray,
        g3: IntArray,
        touched: list[IntArray],
        g: FloatArray,
        parent: IntArray,
        stamp: IntArray,
    ) -> SearchResult:
        free = self._free
        offsets, move_cost, eps = self._offsets, self._move_cost, self._eps
        f_width, h_width, pshape = self._f_width, self._h_width, self._pshape
        goal_p = g3 + 1
        step = self.step_deg
        buckets: dict[int, list[tuple[IntArray, FloatArray]]] = {}
        heap: list[int] = []

        # Per-axis heuristic terms (|Δ| in node steps → degrees or seconds), so a node's h is
        # three table look-ups instead of an unravel and a norm; on a small grid (5°) h and
        # its bucket are tabulated for every node at once (one look-up per push).
        axis_terms = [
            self.cost.norm(np.outer(np.abs(np.arange(n) - goal_p[j]) * step, np.eye(3)[j]))
            for j, n in enumerate(pshape)
        ]
        combine = np.add if self.cost.metric is Metric.L1 else np.maximum
        s0, s1 = int(self._strides[0]), int(self._strides[1])
        p1, p2 = pshape[1], pshape[2]
        h_all: FloatArray | None = None
        hkey_all: IntArray | None = None
        if free.size <= _TABLE_MAX_NODES:
            h_all = combine.outer(
                combine.outer(axis_terms[0], axis_terms[1]), axis_terms[2]
            ).ravel()
            hkey_all = np.floor(h_all / h_width + 1e-9).astype(np.int64)

        def push(nodes: IntArray, g_nodes: FloatArray) -> None:
            if h_all is not None and hkey_all is not None:
                h = h_all[nodes]
                hkey = hkey_all[nodes]
            else:
                h = combine(
                    combine(axis_terms[0][nodes // s0], axis_terms[1][(nodes // s1) % p1]),
                    axis_terms[2][nodes % p2],
                )
                hkey = np.floor(h / h_width + 1e-9).astype(np.int64)
            key = np.floor((g_nodes + h + eps) / f_width).astype(np.int64) * _KEY_SPAN + hkey
            k0 = int(key[0])
            if len(key) == 1 or (key == k0).all():
                if k0 not in buckets:
                    buckets[k0] = []
                    heapq.heappush(heap, k0)
                buckets[k0].append((nodes, g_nodes))
                return
            order = np.argsort(key, kind="stable")
            ks = key[order]
            cut = np.flatnonzero(ks[1:] != ks[:-1]) + 1
            bounds = [0, *cut.tolist(), len(ks)]
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                k = int(ks[a])
                part = order[a:b]
                if k not in buckets:
                    buckets[k] = []
                    heapq.heappush(heap, k)
                buckets[k].append((nodes[part], g_nodes[part]))

        g[start] = 0.0
        push(np.array([start], dtype=np.int64), np.array([0.0]))
        expanded = iterations = 0
        checked = False
        while heap:
            k = heap[0]
            if g[goal] <= (k // _KEY_SPAN) * f_width + eps:
                break  # every open node has f >= g(GOAL): GOAL's cost is optimal
            if not checked and expanded > self._component_check_after:
                checked = True
                self._check_components(s3, g3)
            heapq.heappop(heap)
            parts = buckets.pop(k)
            # Small buckets cost a numpy round each: once a search runs long, take further
            # buckets of the next few f levels into the same batch (any order is correct: a
            # node improved later is re-opened; it costs some re-expansions).
            size = sum(len(p[0]) for p in parts)
            merge = iterations >= self._merge_after
            while (
                merge
                and size < self._min_batch
                and heap
                and heap[0] // _KEY_SPAN <= k // _KEY_SPAN + self._f_slack
            ):
                more = buckets.pop(heapq.heappop(heap))
                parts += more
                size += sum(len(p[0]) for p in more)
            if len(parts) == 1:
                nodes, g_ins = parts[0]
            else:
                nodes = np.concatenate([p[0] for p in parts])
                g_ins = np.concatenate([p[1] for p in parts])
            batch = nodes[g[nodes] >= g_ins - eps]  # drop superseded entries
            if batch.size == 0:
                continue
            if batch.size > 1:
                batch = _dedupe(batch, stamp)
            iterations += 1
            expanded += batch.size
            nbr = batch[:, np.newaxis] + offsets
            cand = g[batch][:, np.newaxis] + move_cost
            ok = free[nbr]
            ok &= cand < g[nbr] - eps
            row, col = np.nonzero(ok)
            if row.size == 0:
                continue
            tgt = nbr[row, col]
            val = cand[row, col]
            np.minimum.at(g, tgt, val)
            win = val <= g[tgt]
            tgt = tgt[win]
            parent[tgt] = batch[row[win]]  # ties: any winner is a cheapest parent
            improved = _dedupe(tgt, stamp) if tgt.size > 1 else tgt
            touched.append(improved)
            push(improved, g[improved])

        if not np.isfinite(g[goal]):
            raise NoPath(
                f"GOAL node {tuple(g3.tolist())} is not reachable from START node "
                f"{tuple(s3.tolist())}: "
                f"all {expanded} CLEAR nodes connected to START were searched"
            )
        chain = [goal]
        while chain[-1] != start:
            chain.append(int(parent[chain[-1]]))
        flat = np.asarray(chain[::-1], dtype=np.int64)
        path = np.stack(np.unravel_index(flat, pshape), axis=1).astype(np.int64) - 1
        return SearchResult(
            path_idx=path, cost=float(g[goal]), expanded=expanded, iterations=iterations
        )


def _dedupe(nodes: IntArray, stamp: IntArray) -> IntArray:
    """The distinct entries of `nodes`, without sorting (np.unique costs ~30 µs a call here).

    Each entry writes its position into `stamp` (any stale content is overwritten first);
    for repeated entries exactly one write survives (numpy does not say which, and it does
    not matter), and the entry whose position survived is kept, in input order.  Stale
    content needs no reset, so the scratch array travels with the pooled workspace.
    """
    pos = np.arange(nodes.size)
    stamp[nodes] = pos
    kept: IntArray = nodes[stamp[nodes] == pos]
    return kept


def search(
    blocked: BoolArray,
    start_idx: npt.ArrayLike,
    goal_idx: npt.ArrayLike,
    step_deg: float,
    cost: CostModel | None = None,
) -> SearchResult:
    """One-off search (builds a `GridSearch`); see `GridSearch.search`."""
    return GridSearch(blocked, step_deg, cost).search(start_idx, goal_idx)
