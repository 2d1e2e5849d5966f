"""The C-space transform against a brute-force reference (cell/reference.py): dense
sampling of configurations inside units, an independent point model of the arm."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from cell.cspace import METHODS, blocked_units, enclosing_sphere, slice_model
from cell.grid import JointGrid
from cell.kernel import part_motion_mm
from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Sphere
from cell.reference import sampled_blocked_units
from cell.robot import RobotModel, link_points
from cell.scene import load_scene

log = logging.getLogger(__name__)

MODEL = RobotModel()
ROOT = Path(__file__).resolve().parents[2] / "scenes"
SCENES = sorted(
    p for p in ROOT.rglob("*.toml") if "static" not in p.parts
)  # static: not under the camera


def _check(
    obstacles: list[Obstacle], grid: JointGrid, per_axis: int, methods: tuple[str, ...] = ("exact",)
) -> dict[str, float]:
    """Zero false-CLEAR for each method; returns the over-blocked fraction of each."""
    ref = sampled_blocked_units(obstacles, grid, MODEL, per_axis)
    overs = {}
    for method in methods:
        ours = blocked_units(obstacles, grid, MODEL, method)
        false_clear = ref & ~ours
        assert not false_clear.any(), (
            f"{method}: {false_clear.sum()} false-CLEAR units, e.g. {np.argwhere(false_clear)[:3]}"
        )
        overs[method] = float((ours & ~ref).sum() / max(1, ours.sum()))
        log.info(
            "%s %s: %d blocked, reference %d, over-blocked %.1f %%",
            method,
            obstacles,
            ours.sum(),
            ref.sum(),
            100 * overs[method],
        )
    return overs


COARSE = JointGrid(10.0)


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_shipped_scene_has_no_false_clear(path: Path) -> None:
    over = _check(list(load_scene(path).obstacles), COARSE, per_axis=5)["exact"]
    assert over < 0.25


def test_fig4_5_at_5_degrees_all_methods() -> None:
    obstacles = list(load_scene(ROOT / "fig4_5_upright_cylinder.toml").obstacles)
    grid = JointGrid(5.0)
    overs = _check(obstacles, grid, per_axis=5, methods=METHODS)
    assert overs["exact"] < 0.08  # 125 samples per unit miss contacts: an upper estimate
    assert overs["exact"] < overs["spheres"] and overs["exact"] < overs["slices"]


def _random_obstacle(rng: np.random.Generator) -> Obstacle:
    x, y = rng.uniform(-200, 200), rng.uniform(190, 390)
    kind = rng.integers(4)
    if kind == 0:
        return Cylinder((x, y), rng.uniform(20, 90), rng.uniform(30, 250))
    if kind == 1:
        return Cylinder(
            (x, y), rng.uniform(20, 60), rng.uniform(60, 160), axis=str(rng.choice(["x", "y"]))
        )  # type: ignore[arg-type]
    if kind == 2:
        return Box((x, y), tuple(rng.uniform(20, 120, size=3)), yaw_deg=rng.uniform(-90, 90))  # type: ignore[arg-type]
    return Sphere((x, y, rng.uniform(-200, 250)), rng.uniform(0, 60))


@pytest.mark.parametrize("seed", range(4))
def test_random_scenes_have_no_false_clear(seed: int) -> None:
    rng = np.random.default_rng(seed)
    obstacles = [_random_obstacle(rng) for _ in range(rng.integers(1, 3))]
    _check(obstacles, COARSE, per_axis=4, methods=METHODS)


def test_bench_half_space() -> None:
    _check([HalfSpace()], COARSE, per_axis=4)


def test_no_obstacles_and_bad_method() -> None:
    assert not blocked_units([], COARSE).any()
    with pytest.raises(ValueError, match="unknown method"):
        blocked_units([Sphere((0, 300, 0), 10)], COARSE, method="octree")
    with pytest.raises(ValueError, match="bounded obstacle"):
        blocked_units([HalfSpace()], COARSE, method="slices")


def test_models_contain_the_obstacle() -> None:
    can = Cylinder((0.0, 310.0), 60.0, 140.0)
    s = enclosing_sphere(can)
    assert s.radius_mm == pytest.approx(np.hypot(30, 70))
    sl = slice_model(can)
    assert sl.d_min_mm == pytest.approx(280.0) and sl.d_max_mm == pytest.approx(np.hypot(30, 340))
    assert sl.t1_min_deg < 90 < sl.t1_max_deg


def test_point_object_in_every_model() -> None:
    """The §6.6 point object (radius 0): a degenerate footprint still gives a slice model."""
    point = [Sphere((0.0, 210.0, 50.0), 0.0)]
    counts = {m: int(blocked_units(point, COARSE, method=m).sum()) for m in METHODS}
    assert 0 < counts["exact"] == counts["spheres"] <= counts["slices"]
    _check(point, COARSE, per_axis=4, methods=METHODS)


def test_rotating_an_obstacle_about_z_shifts_the_units() -> None:
    """An upright cylinder turned by one step about the base axis blocks the same units, shifted."""
    grid = JointGrid(10.0)
    r = 300.0
    a = np.radians([60.0, 70.0])
    one = blocked_units([Cylinder((r * np.cos(a[0]), r * np.sin(a[0])), 60, 140)], grid)
    two = blocked_units([Cylinder((r * np.cos(a[1]), r * np.sin(a[1])), 60, 140)], grid)
    assert one.sum() > 0
    np.testing.assert_array_equal(one[:-1], two[1:])


def test_motion_bound_holds_for_every_point_of_the_arm() -> None:
    """part_motion_mm bounds the displacement of every link point over its joint box,
    linearly along each link (the property the exact transform rests on)."""
    rng = np.random.default_rng(42)
    n = 4000
    lo_lim, hi_lim = np.array([-150.0, -30.0, 90.0]), np.array([150.0, 110.0, 180.0])
    half = rng.uniform(0.0, [8.0, 8.0, 8.0], size=(n, 3))
    centre = rng.uniform(lo_lim, hi_lim, size=(n, 3))
    lo, hi = np.maximum(centre - half, lo_lim), np.minimum(centre + half, hi_lim)
    centre = (lo + hi) / 2.0
    q = rng.uniform(lo, hi)  # one configuration in each box
    corner = np.where(rng.integers(0, 2, size=(n, 3)) == 1, lo, hi)  # and one corner
    g = part_motion_mm(lo, hi)
    t = np.linspace(0.0, 1.0, 21)
    for other in (q, corner):
        p_c, p_q = link_points(centre, per_link=20), link_points(other, per_link=20)
        moved = np.linalg.norm(p_q - p_c, axis=2)  # (n, 41): upper arm 0..19, forearm 20..40
        upper_bound = t[:20][None, :] * g[:, 0:1]
        fore_bound = (1 - t)[None, :] * g[:, 1:2] + t[None, :] * g[:, 2:3]
        assert np.all(moved[:, :20] <= upper_bound + 1e-9)
        assert np.all(moved[:, 20:] <= fore_bound + 1e-9)


def test_coarser_refinement_is_faster_to_decide_and_still_conservative() -> None:
    obstacles = list(load_scene(ROOT / "fig4_5_upright_cylinder.toml").obstacles)
    ref = sampled_blocked_units(obstacles, COARSE, MODEL, per_axis=4)
    fine = blocked_units(obstacles, COARSE, refine_stop_mm=2.0)
    coarse = blocked_units(obstacles, COARSE, refine_stop_mm=8.0)
    assert not (ref & ~coarse).any() and not (ref & ~fine).any()
    assert coarse.sum() >= fine.sum()
    with pytest.raises(ValueError, match="refine_stop_mm"):
        blocked_units(obstacles, COARSE, refine_stop_mm=0.0)
