"""Post-processing never makes a path invalid and never longer; exact unit traversal."""

from __future__ import annotations

import numpy as np
import pytest

from cell.grid import JointGrid, segments_clear
from services.planner.search import CostModel, Metric, NoPath, search
from services.planner.smoothing import (
    cheapest_subsequence,
    intermediate,
    merge_diagonals,
    remove_constant_steps,
    shortcut,
    string_pull,
)


def test_merge_diagonals_reproduces_the_dissertation_examples() -> None:
    """§6.4: the two worked examples (in 5° node steps)."""
    first = np.array([[60, 20, 170], [65, 20, 170], [65, 25, 175], [65, 25, 175]]) // 5
    assert (merge_diagonals(first) * 5).tolist() == [[60, 20, 170], [65, 25, 175]]
    second = np.array([[60, 20, 170], [65, 20, 170], [65, 25, 170], [70, 25, 170]]) // 5
    merged = merge_diagonals(second) * 5
    assert merged.tolist() == [[60, 20, 170], [65, 25, 170], [70, 25, 170]]


def test_remove_constant_steps_reproduces_the_dissertation_examples() -> None:
    """§6.4: runs of constant joint motion collapse to their ends."""
    run1 = np.array([[40, -20, 100], [45, -20, 100], [50, -20, 100], [55, -20, 100]], float)
    assert remove_constant_steps(run1).tolist() == [[40, -20, 100], [55, -20, 100]]
    run2 = np.array(
        [[60, 10, 140], [65, 15, 140], [70, 20, 140], [75, 25, 140], [80, 30, 140]], float
    )
    assert remove_constant_steps(run2).tolist() == [[60, 10, 140], [80, 30, 140]]


def brute_units(grid: JointGrid, a: np.ndarray, b: np.ndarray) -> set[tuple[int, ...]]:
    """Units visited by dense sampling (misses only pieces shorter than 1/20000 of the segment)."""
    t = np.linspace(0, 1, 20_001)[:, None]
    return {tuple(x) for x in grid.nearest(a + t * (b - a)).tolist()}


def test_segments_clear_visits_exactly_the_units_crossed() -> None:
    rng = np.random.default_rng(3)
    grid = JointGrid(5.0, (0.0, 0.0, 90.0), (40.0, 40.0, 130.0))
    for _ in range(12):
        a = rng.uniform((0, 0, 90), (40, 40, 130))
        b = rng.uniform((0, 0, 90), (40, 40, 130))
        units = brute_units(grid, a, b)
        for unit in units:
            blocked = grid.empty()
            blocked[unit] = True
            assert not segments_clear(blocked, grid, a, b)[0]
        blocked = np.ones(grid.shape, dtype=bool)
        blocked[tuple(np.array(sorted(units)).T)] = False
        assert segments_clear(blocked, grid, a, b)[0]


@pytest.mark.parametrize("move", [1e-7, 0.3, 2.0])
def test_segments_from_a_unit_boundary_check_the_side_they_enter(move: float) -> None:
    """A point on a boundary belongs to both closed units: leaving into the CLEAR one is
    clear, entering the BLOCKED one is not, however little (a slow joint)."""
    grid = JointGrid(5.0, (0.0, 0.0, 90.0), (40.0, 40.0, 130.0))
    blocked = grid.empty()
    blocked[2, 3, 4] = True  # unit θ1 ∈ [7.5, 12.5]
    a = np.array([7.5, 15.0, 110.0])  # on the boundary between units 1 and 2 of θ1
    assert segments_clear(blocked, grid, a, a - [move, 0.0, 0.0])[0]
    assert not segments_clear(blocked, grid, a, a + [move, 0.0, 0.0])[0]
    assert not segments_clear(blocked, grid, a - [move, 0.0, 0.0], a + [move, 0.0, 0.0])[0]


def test_segments_outside_the_limits_are_not_clear() -> None:
    grid = JointGrid(5.0)
    assert not segments_clear(grid.empty(), grid, (0, 0, 180), (0, 0, 185))[0]


@pytest.mark.parametrize("metric", [Metric.L1, Metric.TIME])
def test_post_processing_never_invalid_never_longer(metric: Metric) -> None:
    grid = JointGrid(5.0)
    rng = np.random.default_rng(42)
    cost = CostModel(metric, (30.0, 25.0, 40.0))
    done = 0
    for _ in range(30):
        blocked = grid.empty()
        for _ in range(int(rng.integers(1, 6))):  # random boxes of joint space
            lo = rng.integers(0, np.array(grid.shape) - 4)
            hi = lo + rng.integers(2, 12, size=3)
            blocked[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
        s = tuple(int(x) for x in rng.integers(0, grid.shape))
        g = tuple(int(x) for x in rng.integers(0, grid.shape))
        if blocked[s] or blocked[g]:
            continue
        try:
            raw = grid.angles(search(blocked, s, g, 5.0, cost).path_idx)
        except NoPath:
            continue
        done += 1
        stages = [raw]
        stages.append(grid.angles(merge_diagonals(grid.nearest(raw))))
        stages.append(remove_constant_steps(stages[-1]))
        pulled = string_pull(stages[-1], blocked, grid)
        best = cheapest_subsequence(stages[-1], blocked, grid, cost.norm)
        assert cost.path_cost(best) <= cost.path_cost(pulled) + 1e-9  # greedy is a candidate
        stages.append(best)
        stages.append(shortcut(stages[-1], blocked, grid, cost.norm))
        for before, after in zip(stages[:-1], stages[1:], strict=True):
            assert cost.path_cost(after) <= cost.path_cost(before) + 1e-9
            assert segments_clear(blocked, grid, after[:-1], after[1:]).all()
            assert np.allclose(after[0], raw[0]) and np.allclose(after[-1], raw[-1])
    assert done >= 15


def test_intermediate_configurations_are_close_and_on_the_segments() -> None:
    path = np.array([[0.0, 0.0, 180.0], [12.0, -3.0, 170.0], [12.0, 40.0, 170.0]])
    pts, via = intermediate(path, 5.0)
    assert np.abs(np.diff(pts, axis=0)).max() <= 5.0 + 1e-9
    assert np.allclose(pts[via], path)
    assert len(pts) == 1 + 3 + 9
