"""Robot-model clearances against python-fcl and against dense sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.collision import (
    bench_clearance_mm,
    clearance_mm,
    in_collision,
    part_clearance_bounds,
    segment_distance_bounds,
)
from cell.obstacles import Box, Cylinder, Obstacle, Polyhedron, Slice, Sphere
from cell.reference import rotation_z_to
from cell.robot import BENCH_Z_MM, LOWER_DEG, UPPER_DEG, RobotModel, elbow_and_foretip

fcl = pytest.importorskip("fcl", reason="python-fcl (the bench extra) is the reference here")

MODEL = RobotModel()


def _fcl_object(obstacle: Obstacle) -> fcl.CollisionObject:
    if isinstance(obstacle, Sphere):
        return fcl.CollisionObject(
            fcl.Sphere(obstacle.radius_mm), fcl.Transform(np.array(obstacle.centre_mm))
        )
    if isinstance(obstacle, Box):
        centre, rot, half = obstacle._frame
        return fcl.CollisionObject(fcl.Box(*(2 * half)), fcl.Transform(rot, centre))
    if isinstance(obstacle, Cylinder):
        centre, k, r, half = obstacle._frame
        rot = rotation_z_to(np.eye(3)[k])
        return fcl.CollisionObject(fcl.Cylinder(r, 2 * half), fcl.Transform(rot, centre))
    raise TypeError(obstacle)


def _fcl_capsule_distance(
    a: np.ndarray, b: np.ndarray, radius: float, obj: fcl.CollisionObject
) -> float:
    d = b - a
    cap = fcl.CollisionObject(
        fcl.Capsule(radius, float(np.linalg.norm(d))), fcl.Transform(rotation_z_to(d), (a + b) / 2)
    )
    return float(fcl.distance(cap, obj, fcl.DistanceRequest(), fcl.DistanceResult()))


OBSTACLES: list[Obstacle] = [
    Sphere((0.0, 210.0, 50.0), 20.0),
    Cylinder((0.0, 310.0), 60.0, 140.0),
    Cylinder((60.0, 250.0), 60.0, 140.0, axis="x"),
    Cylinder((-60.0, 250.0), 60.0, 140.0, axis="y"),
    Box((30.0, 280.0), (110.0, 55.0, 35.0), yaw_deg=25.0),
]


@pytest.mark.parametrize(
    "obstacle", OBSTACLES, ids=lambda o: type(o).__name__ + getattr(o, "axis", "")
)
def test_capsule_distance_matches_fcl(obstacle: Obstacle) -> None:
    """Positive gaps agree with fcl's capsule distance, and are never larger."""
    rng = np.random.default_rng(11)
    a = rng.uniform([-300, 0, -220], [300, 500, 300], size=(150, 3))
    b = a + rng.normal(size=(150, 3)) * 120
    lower, upper = segment_distance_bounds(obstacle, a, b)
    assert np.all(lower <= upper + 1e-12)
    obj = _fcl_object(obstacle)
    radius = 20.0
    ours = lower - radius
    ref = np.array([_fcl_capsule_distance(p, q, radius, obj) for p, q in zip(a, b, strict=True)])
    gap = ref > 1.0
    assert gap.sum() > 50
    np.testing.assert_allclose(ours[gap], ref[gap], atol=0.05)
    assert np.all(ours[gap] <= ref[gap] + 1e-3)
    assert np.all(ours[ref <= 0.0] <= 1e-3)


@pytest.mark.parametrize(
    "obstacle",
    [
        *OBSTACLES,
        Polyhedron(Box((30.0, 280.0), (110.0, 55.0, 35.0), 25.0).vertices_mm),
        Slice(60.0, 100.0, 200.0, 300.0, 100.0),
    ],
    ids=lambda o: type(o).__name__ + getattr(o, "axis", ""),
)
def test_segment_bounds_bracket_dense_sampling(obstacle: Obstacle) -> None:
    """lower <= min over 1001 points along the segment, and close to it."""
    rng = np.random.default_rng(5)
    a = rng.uniform([-300, 0, -220], [300, 500, 300], size=(100, 3))
    b = a + rng.normal(size=(100, 3)) * 150
    lower, upper = segment_distance_bounds(obstacle, a, b)
    t = np.linspace(0, 1, 1001)[None, :, None]
    dense = obstacle.signed_distance(a[:, None, :] + t * (b - a)[:, None, :]).min(axis=1)
    exact_depth = not isinstance(obstacle, Slice)  # a slice's depth is only indicative
    check = np.ones_like(dense, bool) if exact_depth else dense > 0
    assert np.all(lower[check] <= dense[check] + 1e-9)
    mismatch = (lower <= 0) != (dense <= 0)  # the sign may differ only right at the surface
    assert np.all(np.abs(dense[mismatch]) < 1.0)
    assert np.all(dense <= upper + 0.2)  # the upper bound is an attained value (or 3 samples)
    slack = 1.0 if isinstance(obstacle, Slice) else 0.2  # slice cover: circumscribed arcs
    assert np.all(dense[check] - lower[check] < slack)


def test_robot_clearance_against_sampled_surface_points() -> None:
    """The clearance of whole configurations against points along each link."""
    rng = np.random.default_rng(2)
    q = rng.uniform(LOWER_DEG, UPPER_DEG, size=(500, 3))
    obstacles = OBSTACLES[:2]
    clr = clearance_mm(q, obstacles, MODEL)
    elbow, tip = elbow_and_foretip(q)
    t = np.linspace(0, 1, 801)[None, :, None]
    up = t * elbow[:, None, :]
    fore = elbow[:, None, :] + t * (tip - elbow)[:, None, :]
    ref = np.full(q.shape[0], np.inf)
    for o in obstacles:
        ref = np.minimum.reduce(
            [
                ref,
                o.signed_distance(up).min(axis=1) - MODEL.upper_arm_radius_mm,
                o.signed_distance(fore).min(axis=1) - MODEL.forearm_radius_mm,
                o.signed_distance(tip) - MODEL.gripper_radius_mm,
            ]
        )
    assert np.all(clr <= ref + 1e-9)
    assert np.all(ref - clr < 0.5)
    np.testing.assert_array_equal(in_collision(q, obstacles, MODEL), clr <= 0)


def test_park_and_bench() -> None:
    park = np.array([0.0, 0.0, 180.0])
    # arm horizontal at Z = 0: the lowest surface is the upper arm's 80 mm radius
    assert bench_clearance_mm(park)[0] == pytest.approx(-BENCH_Z_MM - 80.0)
    down = np.array([[0.0, -30.0, 90.0]])
    elbow, tip = elbow_and_foretip(down)
    expected = min(elbow[0, 2] - 80.0, tip[0, 2] - 60.0) - BENCH_Z_MM
    assert bench_clearance_mm(down)[0] == pytest.approx(expected)
    assert math.isinf(clearance_mm(park, [])[0])


def test_part_bounds_shape() -> None:
    q = np.array([[90.0, 0.0, 180.0], [90.0, 45.0, 120.0]])
    elbow, tip = elbow_and_foretip(q)
    lower, upper = part_clearance_bounds(elbow, tip, OBSTACLES, MODEL)
    assert lower.shape == upper.shape == (2, 3)
    assert np.all(lower <= upper + 1e-12)
