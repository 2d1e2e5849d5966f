"""The plotting functions write real PNGs of the right content from a small synthetic grid."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cell.grid import JointGrid
from services.cellup.plot import (
    blocked_angles,
    plot_foretips,
    plot_path,
    plot_slices,
    plot_trace,
    slice_indices,
)
from services.cellup.report import Trace

PNG = b"\x89PNG\r\n\x1a\n"


def synthetic_blocked(grid: JointGrid) -> np.ndarray:
    blocked = grid.empty()
    blocked[20:25, 5:10, 3:8] = True
    return blocked


def test_slice_indices_spread_over_the_blocked_base_angles() -> None:
    grid = JointGrid(step_deg=5.0)
    blocked = grid.empty()
    blocked[10:40, 0, 0] = True
    rows = slice_indices(blocked, 12)
    assert len(rows) == 12 and rows[0] == 10 and rows[-1] == 39 and np.all(np.diff(rows) > 0)


def test_blocked_angles_are_the_nodes() -> None:
    grid = JointGrid(step_deg=5.0)
    angles = blocked_angles(synthetic_blocked(grid), grid)
    assert angles.shape == (5 * 5 * 5, 3)
    assert angles[:, 0].min() == grid.axis_deg(0)[20] and angles[:, 2].max() == grid.axis_deg(2)[7]


def test_pictures_are_written(tmp_path: Path) -> None:
    grid = JointGrid(step_deg=5.0)
    blocked = synthetic_blocked(grid)
    outs = [
        plot_slices(blocked, grid, tmp_path / "slices.png"),
        plot_foretips([("obstacles", blocked, "black")], grid, tmp_path / "tips.png"),
        plot_path(
            np.array([[30, 5, 100], [90, 30, 120], [140, 5, 105]], float), [], tmp_path / "path.png"
        ),
    ]
    trace = Trace(
        state_t=[0.0, 0.1],
        q_deg=[(0.0, 0.0, 180.0), (1.0, 0.0, 179.0)],
        currents_t=[0.0, 0.05],
        currents_a=[(0.1, 0.2, 0.3), (0.2, 0.1, 0.0)],
    )
    outs.append(plot_trace(trace, tmp_path / "trace.png"))
    for out in outs:
        data = out.read_bytes()
        assert data.startswith(PNG) and len(data) > 5_000, out
