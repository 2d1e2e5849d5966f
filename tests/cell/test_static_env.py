"""The static environment: bench top, optional polyhedra, on-disk cache."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import HalfSpace
from cell.robot import RobotModel, elbow_and_foretip
from cell.static_env import (
    CACHE_ENV,
    cache_key,
    default_cache_dir,
    static_blocked,
    static_obstacles,
)

STATIC = Path(__file__).resolve().parents[2] / "scenes" / "static" / "camera_stand.toml"


def test_bench_only_and_cached(tmp_path: Path) -> None:
    grid = JointGrid(5.0)
    first = static_blocked(grid, cache_dir=tmp_path)
    files = list(tmp_path.glob("static-*.npy"))
    assert len(files) == 1
    np.testing.assert_array_equal(first, blocked_units([HalfSpace()], grid))
    # the same for every base angle; the arm pointing down at the bench is blocked
    assert (first == first[:1]).all()
    assert first[tuple(grid.nearest([0, -30, 90])[0])]
    t = time.perf_counter()
    again = static_blocked(grid, cache_dir=tmp_path)
    assert time.perf_counter() - t < 0.5
    np.testing.assert_array_equal(first, again)


def test_parked_arm_is_clear_of_the_bench(tmp_path: Path) -> None:
    grid = JointGrid(5.0)
    blocked = static_blocked(grid, cache_dir=tmp_path)
    assert not blocked[tuple(grid.nearest([0, 0, 180])[0])]


def test_key_depends_on_content_grid_and_model(tmp_path: Path) -> None:
    other = tmp_path / "other.toml"
    other.write_text(STATIC.read_text().replace("400]", "300]"))
    keys = {
        cache_key(JointGrid(5.0), RobotModel(), None),
        cache_key(JointGrid(10.0), RobotModel(), None),
        cache_key(JointGrid(5.0), RobotModel(upper_arm_radius_mm=90.0), None),
        cache_key(JointGrid(5.0), RobotModel(), STATIC),
        cache_key(JointGrid(5.0), RobotModel(), other),
    }
    assert len(keys) == 5


def test_polyhedra_add_blocked_units(tmp_path: Path) -> None:
    assert [o.name for o in static_obstacles(STATIC)] == ["bench", "camera post", "plinth"]
    post = tmp_path / "post.toml"  # a small polyhedron keeps the test quick
    post.write_text(
        '[[obstacle]]\nshape = "polyhedron"\nvertices = ['
        "[-30, 300, -225], [30, 300, -225], [0, 340, -225], [0, 320, -100]]\n"
    )
    grid = JointGrid(10.0)
    bench = static_blocked(grid, cache_dir=tmp_path)
    both = static_blocked(grid, polyhedra_file=post, cache_dir=tmp_path)
    assert (both >= bench).all() and both.sum() > bench.sum()
    assert len(list(tmp_path.glob("static-*.npy"))) == 2
    np.testing.assert_array_equal(
        both, static_blocked(grid, polyhedra_file=post, cache_dir=tmp_path)
    )


def test_corrupt_cache_is_recomputed(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    grid = JointGrid(10.0)
    good = static_blocked(grid, cache_dir=tmp_path)
    (path,) = tmp_path.glob("static-*.npy")
    path.write_bytes(b"not an npy file")
    again = static_blocked(grid, cache_dir=tmp_path)
    np.testing.assert_array_equal(good, again)
    assert "recomputing" in caplog.text
    np.save(path, np.zeros((2, 2), bool))
    np.testing.assert_array_equal(good, static_blocked(grid, cache_dir=tmp_path))


def test_bad_polyhedra_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[obstacle]]\nshape = "polyhedron"\nvertices = [[0, 0, 0]]\n')
    with pytest.raises(ValueError, match="bad.toml"):
        static_blocked(JointGrid(10.0), polyhedra_file=bad, cache_dir=tmp_path)


def test_default_cache_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv(CACHE_ENV)
    assert default_cache_dir().parts[-2:] == (".cache", "workcell")


def test_blocked_units_touch_the_bench() -> None:
    """Every BLOCKED unit's neighbourhood really comes near the bench: spot check with FK."""
    grid = JointGrid(10.0)
    blocked = blocked_units([HalfSpace()], grid)
    idx = np.argwhere(blocked)
    elbow, tip = elbow_and_foretip(grid.angles(idx))
    lowest = np.minimum(elbow[:, 2] - 80.0, tip[:, 2] - 60.0)
    # within a 10° unit nothing moves more than ≈ 80 mm
    assert (lowest < -225.0 + 85.0).all()
