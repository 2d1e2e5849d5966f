"""Obstacle models: exact signed distances against independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cell.obstacles import (
    UNKNOWN_TOP_Z_MM,
    Box,
    Cylinder,
    HalfSpace,
    Polyhedron,
    Slice,
    Sphere,
)
from cell.robot import BENCH_Z_MM


def _random_points(rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    return rng.uniform([-400, -100, -260], [400, 600, 300], size=(n, 3))


def _surface_cloud(obstacle: object, rng: np.random.Generator, n: int = 300_000) -> np.ndarray:
    """Points sampled densely in the bounding box and kept where the solid's boundary is near."""
    lo, hi = obstacle.bounds()  # type: ignore[attr-defined]
    p = rng.uniform(lo, hi, size=(n, 3))
    return p[obstacle.signed_distance(p) <= 0.0]  # type: ignore[attr-defined]


def test_box_matches_its_polyhedron() -> None:
    rng = np.random.default_rng(1)
    box = Box((40.0, 300.0), (110.0, 55.0, 35.0), yaw_deg=30.0)
    poly = Polyhedron(box.vertices_mm)
    p = _random_points(rng)
    np.testing.assert_allclose(box.signed_distance(p), poly.signed_distance(p), atol=1e-9)


@pytest.mark.parametrize(
    "obstacle",
    [
        Sphere((0.0, 250.0, -150.0), 50.0),
        Cylinder((0.0, 310.0), 60.0, 140.0),
        Cylinder((50.0, 280.0), 60.0, 140.0, axis="x"),
        Cylinder((-50.0, 280.0), 60.0, 140.0, axis="y"),
        Box((20.0, 300.0), (70.0, 70.0, 70.0), yaw_deg=15.0),
        Slice(60.0, 100.0, 200.0, 300.0, 100.0),
    ],
    ids=["sphere", "upright", "lying-x", "lying-y", "box", "slice"],
)
def test_signed_distance_against_sampled_solid(obstacle: object) -> None:
    """Outside: the distance equals the distance to the nearest sampled interior point."""
    rng = np.random.default_rng(7)
    cloud = _surface_cloud(obstacle, rng)
    p = _random_points(rng, 300)
    sd = obstacle.signed_distance(p)  # type: ignore[attr-defined]
    outside = sd > 5.0
    brute, _ = cKDTree(cloud).query(p[outside])
    # the sampled cloud lies inside the solid: brute force is never below the truth
    assert np.all(sd[outside] <= brute + 1e-9)
    assert np.all(brute - sd[outside] < 4.0)  # sampling density ≈ a few mm


def test_inside_is_negative_and_depth_bounded() -> None:
    cyl = Cylinder((0.0, 310.0), 60.0, 140.0)
    centre = np.array([[0.0, 310.0, BENCH_Z_MM + 70.0]])
    assert cyl.signed_distance(centre)[0] == pytest.approx(-30.0)
    s = Slice(60.0, 100.0, 200.0, 300.0, 100.0)
    a = math.radians(80.0)
    inside = np.array([[250 * math.cos(a), 250 * math.sin(a), BENCH_Z_MM + 50.0]])
    assert s.signed_distance(inside)[0] == pytest.approx(-50.0)


def test_unknown_height_extends_above_reach() -> None:
    cyl = Cylinder((0.0, 310.0), 60.0, math.inf)
    lo, hi = cyl.bounds()
    assert hi[2] == UNKNOWN_TOP_Z_MM and lo[2] == BENCH_Z_MM
    assert cyl.signed_distance(np.array([[0.0, 310.0, 500.0]]))[0] < 0


def test_half_space() -> None:
    bench = HalfSpace()
    assert bench.signed_distance(np.array([[1.0, 2.0, 0.0]]))[0] == pytest.approx(-BENCH_Z_MM)


def test_slice_cover_contains_slice() -> None:
    rng = np.random.default_rng(3)
    s = Slice(-20.0, 47.0, 120.0, 330.0, 80.0)
    inside = _surface_cloud(s, rng, 20_000)
    cover = np.minimum.reduce([piece.signed_distance(inside) for piece in s.convex_pieces()])
    assert inside.shape[0] > 500 and np.all(cover <= 1e-9)


@pytest.mark.parametrize(
    ("factory", "message"),
    [
        (lambda: Sphere((0.0, 0.0), 10.0), "centre_mm"),
        (lambda: Sphere((0.0, 0.0, 0.0), -1.0), "radius_mm"),
        (lambda: Cylinder((0.0, 0.0), 10.0, 10.0, axis="w"), "axis"),  # type: ignore[arg-type]
        (lambda: Cylinder((0.0, 0.0), 10.0, math.inf, axis="x"), "unknown height"),
        (lambda: Box((0.0, 0.0), (1.0, 0.0, 1.0)), "size_mm"),
        (lambda: Polyhedron(((0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0))), "solid"),
        (lambda: Slice(10.0, 5.0, 100.0, 200.0, 50.0), "t1_max_deg"),
        (lambda: Slice(0.0, 5.0, 300.0, 200.0, 50.0), "d_min_mm"),
    ],
)
def test_bad_input_is_rejected(factory: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        factory()  # type: ignore[operator]


def test_footprints() -> None:
    assert Cylinder((0.0, 310.0), 60.0, 140.0).footprint_xy(32).shape == (32, 2)
    rect = Cylinder((0.0, 310.0), 60.0, 140.0, axis="x").footprint_xy()
    np.testing.assert_allclose(np.ptp(rect, axis=0), [140.0, 60.0])
    box = Box((0.0, 300.0), (100.0, 50.0, 20.0), yaw_deg=90.0).footprint_xy()
    np.testing.assert_allclose(np.ptp(box, axis=0), [50.0, 100.0], atol=1e-9)
    assert Slice(60.0, 100.0, 200.0, 300.0, 100.0).footprint_xy().shape[1] == 2
