"""Global search: optimal against a brute-force Dijkstra, resolution-complete, valid moves."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

import services.planner.search as search_module
from cell.grid import JointGrid
from services.planner.search import STENCIL, CostModel, GridSearch, Metric, NoPath, search


def oracle(
    blocked: np.ndarray, start: tuple[int, ...], goal: tuple[int, ...], cost: CostModel, step: float
) -> float | None:
    """A plain Dijkstra over the 26-neighbour graph, one node at a time."""
    move = cost.norm(STENCIL * step)
    best = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > best[u]:
            continue
        if u == goal:
            return d
        for off, c in zip(STENCIL.tolist(), move.tolist(), strict=True):
            v = (u[0] + off[0], u[1] + off[1], u[2] + off[2])
            if not all(0 <= x < n for x, n in zip(v, blocked.shape, strict=True)) or blocked[v]:
                continue
            if d + c < best.get(v, np.inf) - 1e-12:
                best[v] = d + c
                heapq.heappush(heap, (d + c, v))
    return None


def random_case(rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, ...], tuple[int, ...]]:
    shape = tuple(int(x) for x in rng.integers(3, 10, size=3))
    blocked = rng.random(shape) < rng.uniform(0.2, 0.85)
    start = tuple(int(rng.integers(0, n)) for n in shape)
    goal = tuple(int(rng.integers(0, n)) for n in shape)
    blocked[start] = blocked[goal] = False
    return blocked, start, goal


def check_chain(blocked: np.ndarray, path: np.ndarray) -> None:
    assert not blocked[tuple(path.T)].any(), "a node on the path is BLOCKED"
    assert np.abs(np.diff(path, axis=0)).max(initial=0) <= 1, "a move is not to a 26-neighbour"


@pytest.mark.parametrize("large", [False, True], ids=["small-grid-mode", "large-grid-mode"])
@pytest.mark.parametrize("merge", [False, True], ids=["buckets", "merged-batches"])
@pytest.mark.parametrize("metric", [Metric.L1, Metric.TIME])
def test_cost_equals_brute_force_on_small_grids(
    metric: Metric, merge: bool, large: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both modes of the search: small grids (h tabulated, whole f levels per bucket) and
    large ones (three look-ups per h, (f, h) buckets), forced here on small grids."""
    if large:
        monkeypatch.setattr(search_module, "_TABLE_MAX_NODES", 0)
    rng = np.random.default_rng(42)
    found = missing = 0
    for _ in range(60):
        blocked, start, goal = random_case(rng)
        speeds = (
            tuple(float(v) for v in rng.uniform(0.5, 2.0, size=3))
            if metric is Metric.TIME
            else (1.0, 1.0, 1.0)
        )
        cost = CostModel(metric, speeds)  # type: ignore[arg-type]
        ref = oracle(blocked, start, goal, cost, 5.0)
        if ref is None:
            missing += 1
            with pytest.raises(NoPath):
                search(blocked, start, goal, 5.0, cost)
            continue
        found += 1
        batching = (
            {"merge_after": 0, "min_batch": 64, "f_slack": 3} if merge else {"merge_after": 10**9}
        )
        r = GridSearch(blocked, 5.0, cost, **batching).search(start, goal)  # type: ignore[arg-type]
        assert r.cost == pytest.approx(ref, abs=1e-9)
        assert tuple(r.path_idx[0]) == start and tuple(r.path_idx[-1]) == goal
        check_chain(blocked, r.path_idx)
        assert cost.path_cost(r.path_idx * 5.0) == pytest.approx(r.cost, abs=1e-9)
    assert found > 20 and missing > 3  # both branches really exercised


def test_enclosed_goal_gives_no_path_with_reason() -> None:
    grid = JointGrid(5.0)
    blocked = grid.empty()
    goal = (40, 10, 10)
    blocked[38:43, 8:13, 8:13] = True
    blocked[goal] = False  # a CLEAR pocket inside a BLOCKED shell
    with pytest.raises(NoPath, match="not reachable|enclosed"):
        GridSearch(blocked, 5.0).search((5, 5, 5), goal)


def test_enclosed_goal_found_by_component_check_on_a_large_grid() -> None:
    grid = JointGrid(1.0)
    blocked = grid.empty()
    blocked[200:205, :, :] = True  # a wall across every θ2, θ3: two components
    gs = GridSearch(blocked, 1.0, component_check_after=1000)
    with pytest.raises(NoPath, match="enclosed by BLOCKED units"):
        gs.search((10, 10, 10), (290, 10, 10))


def test_blocked_start_or_goal_is_refused() -> None:
    blocked = np.zeros((5, 5, 5), dtype=bool)
    blocked[0, 0, 0] = True
    with pytest.raises(NoPath, match="START node .* BLOCKED"):
        search(blocked, (0, 0, 0), (4, 4, 4), 5.0)
    with pytest.raises(NoPath, match="GOAL node .* outside"):
        search(blocked, (1, 1, 1), (5, 4, 4), 5.0)


def test_reused_search_gives_the_same_answers() -> None:
    """The work arrays are reset between queries: a second world model sees no stale costs."""
    rng = np.random.default_rng(7)
    blocked, start, goal = random_case(rng)
    while oracle(blocked, start, goal, CostModel(), 5.0) is None:
        blocked, start, goal = random_case(rng)
    gs = GridSearch(blocked, 5.0)
    first = gs.search(start, goal).cost
    other = GridSearch(np.zeros_like(blocked), 5.0).search(start, goal).cost
    assert gs.search(start, goal).cost == first
    assert other <= first


def test_diagonal_moves_cut_corners_the_six_neighbour_search_cannot() -> None:
    """Only the 26-neighbour moves connect nodes that touch at an edge."""
    blocked = np.ones((2, 2, 1), dtype=bool)
    blocked[0, 0, 0] = blocked[1, 1, 0] = False
    r = search(blocked, (0, 0, 0), (1, 1, 0), 5.0, CostModel(Metric.TIME, (10.0, 10.0, 10.0)))
    assert len(r.path_idx) == 2 and r.cost == pytest.approx(0.5)


def test_dedupe_keeps_each_distinct_node_once() -> None:
    rng = np.random.default_rng(5)
    stamp = rng.integers(0, 50, size=200)  # stale content must not matter
    for _ in range(20):
        nodes = rng.integers(0, 200, size=int(rng.integers(1, 300)))
        out = search_module._dedupe(nodes, stamp)
        assert sorted(out.tolist()) == np.unique(nodes).tolist()
