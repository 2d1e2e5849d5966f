"""The §4.8 models (two and four spheres, the semi-solid and hollow spheres), the θ1-range
slices and the bounded unknown height, each against the exact method: never CLEAR where the exact
method blocks, and over-blocking no more than measured (README, fig 4.5 table)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.cspace import (
    METHODS,
    blocked_units,
    bounded_height,
    reach_envelope_mm,
    sphere_cover,
    sphere_model,
)
from cell.grid import JointGrid
from cell.obstacles import Box, Cylinder, Obstacle, Slice
from cell.robot import BENCH_Z_MM, DEFAULT_MODEL

GRID = JointGrid(5.0)
CAN = Cylinder((0.0, 310.0), 60.0, 140.0)
"""§6.6 / fig 4.5: the beer can upright at X = 0, Y = 310."""
BOX = Box((0.0, 310.0), (110.0, 55.0, 35.0))
"""The matchbox flat at the can's place."""
UNKNOWN = Cylinder((0.0, 310.0), 60.0, math.inf)

MODELS = [m for m in METHODS if m != "exact"]
# over-blocked fraction against exact, measured at 5° (README): a little room, not much
MAX_OVER = {
    "slices": 0.8,
    "spheres": 0.7,
    "two_spheres": 0.4,
    "four_spheres": 0.3,
    "semi_solid": 0.7,
    "hollow": 0.7,
}


@pytest.mark.parametrize("obstacle", [CAN, BOX, UNKNOWN], ids=["can", "box", "unknown"])
@pytest.mark.parametrize("method", MODELS)
def test_every_model_blocks_whatever_the_exact_method_blocks(
    obstacle: Obstacle, method: str
) -> None:
    exact = blocked_units([obstacle], GRID)
    ours = blocked_units([obstacle], GRID, method=method)
    missed = exact & ~ours
    assert not missed.any(), f"{method}: {missed.sum()} units CLEAR that exact blocks"
    assert (ours & ~exact).sum() <= MAX_OVER[method] * exact.sum()


def test_more_spheres_block_fewer_units() -> None:
    counts = [
        int(blocked_units([CAN], GRID, method=m).sum())
        for m in ("spheres", "two_spheres", "four_spheres")
    ]
    exact = int(blocked_units([CAN], GRID).sum())
    assert counts[0] > counts[1] > counts[2] > exact


@pytest.mark.parametrize(
    "obstacle",
    [
        CAN,
        BOX,
        Box((50.0, 300.0), (120.0, 40.0, 60.0), yaw_deg=30.0),
        Cylinder((100.0, 250.0), 40.0, 160.0, axis="x"),
        Slice(60.0, 80.0, 250.0, 330.0, 100.0),
    ],
)
@pytest.mark.parametrize("count", [1, 2, 4])
def test_sphere_cover_contains_the_obstacle(obstacle: Obstacle, count: int) -> None:
    """Dense points of the solid (bounding box samples with sd <= 0) lie in some sphere."""
    lo, hi = obstacle.bounds()
    axes = [np.linspace(lo[k], hi[k], 25) for k in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = pts[obstacle.signed_distance(pts) <= 0.0]
    spheres = sphere_cover(obstacle, count)
    assert len(spheres) == count
    inside = np.zeros(len(pts), dtype=bool)
    for s in spheres:
        inside |= s.signed_distance(pts) <= 1e-9
    assert inside.all()


def test_the_can_in_two_and_four_spheres() -> None:
    two, four = sphere_cover(CAN, 2), sphere_cover(CAN, 4)
    assert [s.radius_mm for s in two] == pytest.approx([math.hypot(30, 35)] * 2)
    assert [s.radius_mm for s in four] == pytest.approx([math.hypot(30, 17.5)] * 4)
    assert [s.centre_mm[2] for s in two] == pytest.approx([BENCH_Z_MM + 35, BENCH_Z_MM + 105])


def test_slices_block_only_the_base_angles_the_obstacle_subtends() -> None:
    """The can at 90°: forward-reaching units only near θ1 = 90°, backward-reaching ones
    only near −90° (the opposite side of the base), nothing at θ1 = 0°."""
    units = blocked_units([CAN], GRID, method="slices")
    t1 = np.asarray(GRID.lower_deg[0]) + GRID.step_deg * np.arange(GRID.shape[0])
    rows = units.any(axis=(1, 2))
    near = (np.abs(t1 - 90) <= 30) | (np.abs(t1 + 90) <= 30)
    assert rows.any() and not (rows & ~near).any()
    front = units[np.abs(t1 - 90) <= 30].any(axis=0)
    behind = units[np.abs(t1 + 90) <= 30].any(axis=0)
    assert not (front & behind).any()  # the same (θ2, θ3) cannot reach both ways
    # the fix halved the count: against the copy of both slices to both ranges
    assert units.sum() < 0.55 * 4004


def test_unknown_height_is_cut_at_the_arm_s_reach() -> None:
    bounded = bounded_height(UNKNOWN, DEFAULT_MODEL)
    assert isinstance(bounded, Cylinder)
    top = BENCH_Z_MM + bounded.height_mm
    assert top == pytest.approx(math.sqrt(reach_envelope_mm(DEFAULT_MODEL) ** 2 - 280.0**2))
    assert bounded_height(CAN, DEFAULT_MODEL) is CAN
    # cutting changes nothing for the exact method or the slices
    for method in ("exact", "slices"):
        np.testing.assert_array_equal(
            blocked_units([UNKNOWN], GRID, method=method),
            blocked_units([bounded], GRID, method=method),
        )


def test_unknown_height_in_the_sphere_models_blocks_what_it_must_and_no_more() -> None:
    """One sphere around the column would block all 33,611 units; the stack blocks what
    the column does, and at most a third more."""
    exact = blocked_units([UNKNOWN], GRID)
    ones = sphere_model(UNKNOWN, 1, DEFAULT_MODEL)
    assert len(ones) > 1 and all(s.radius_mm <= 30.0 * math.sqrt(2) + 1e-9 for s in ones)
    spheres = blocked_units([UNKNOWN], GRID, method="spheres")
    assert not (exact & ~spheres).any()
    assert spheres.sum() < 1.35 * exact.sum() < GRID.size
    assert exact.sum() > blocked_units([CAN], GRID).sum()  # taller than the can: more


@pytest.mark.parametrize("obstacle", [CAN, BOX, UNKNOWN], ids=["can", "box", "unknown"])
def test_the_hollow_and_semi_solid_spheres_block_what_the_one_sphere_blocks(
    obstacle: Obstacle,
) -> None:
    """Their inside is filled, not left CLEAR: both contain the one-sphere model, and differ
    from it only by holes filled (none for these)."""
    one = blocked_units([obstacle], GRID, method="spheres")
    for method in ("semi_solid", "hollow"):
        ours = blocked_units([obstacle], GRID, method=method)
        assert not (one & ~ours).any()
        assert (ours & ~one).sum() <= 5


def test_the_hollow_sphere_finds_both_shapes_of_two_spheres() -> None:
    """Two far-apart obstacles, each its own shape in joint space: both found."""
    left, right = Cylinder((-200.0, 250.0), 60.0, 140.0), Cylinder((200.0, 250.0), 60.0, 140.0)
    both = blocked_units([left, right], GRID, method="hollow")
    np.testing.assert_array_equal(
        both,
        blocked_units([left], GRID, method="spheres")
        | blocked_units([right], GRID, method="spheres"),
    )
