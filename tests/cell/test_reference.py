"""The brute-force reference itself: its sampled clearance agrees with the exact capsules
of `cell.collision` and with python-fcl's (an implementation independent of the project)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.collision import clearance_mm
from cell.obstacles import Sphere
from cell.reference import POINTS_PER_LINK, rotation_z_to, sampled_clearance_mm
from cell.robot import DEFAULT_MODEL, LOWER_DEG, UPPER_DEG, elbow_and_foretip

SAMPLING_SLACK_MM = 1.0
"""Spheres 220/16 mm apart along an 80 mm capsule lose at most ~0.3 mm between them."""


def test_a_contact_at_the_elbow_cap_is_seen() -> None:
    """The elbow ends both links, so it carries the upper arm's radius (80 mm), not the
    forearm's (60 mm): an obstacle 70 mm beyond the elbow, away from both links, touches."""
    q = np.array([[90.0, 30.0, 90.0]])
    elbow, foretip = elbow_and_foretip(q)
    upper_dir = elbow[0] / np.linalg.norm(elbow[0])
    fore_dir = (foretip[0] - elbow[0]) / np.linalg.norm(foretip[0] - elbow[0])
    away = upper_dir - fore_dir
    away /= np.linalg.norm(away)
    obstacle = Sphere(tuple(elbow[0] + 75.0 * away), 1.0)  # type: ignore[arg-type]
    exact = float(clearance_mm(q, [obstacle], DEFAULT_MODEL)[0])
    assert exact < 0.0, "the obstacle must touch the upper arm's end cap for this test"
    assert float(sampled_clearance_mm(q, [obstacle], DEFAULT_MODEL)[0]) <= 0.0


def test_sampled_clearance_brackets_the_exact_one() -> None:
    """Sampling can only miss surface: never below the exact clearance, and close above it
    near contact (deep inside, the two measure penetration differently; only the sign counts)."""
    rng = np.random.default_rng(42)
    q = rng.uniform(LOWER_DEG, UPPER_DEG, size=(400, 3))
    for _ in range(20):
        centre = rng.uniform((-400.0, -400.0, -200.0), (400.0, 400.0, 300.0))
        obstacle = Sphere(tuple(centre), float(rng.uniform(5.0, 80.0)))  # type: ignore[arg-type]
        exact = clearance_mm(q, [obstacle], DEFAULT_MODEL)
        sampled = sampled_clearance_mm(q, [obstacle], DEFAULT_MODEL, POINTS_PER_LINK)
        assert np.all(sampled >= exact - 1e-6)
        near = exact > -10.0
        assert np.all(sampled[near] <= exact[near] + SAMPLING_SLACK_MM)


def test_sampled_clearance_agrees_with_python_fcl() -> None:
    """An implementation independent of the project: python-fcl's capsules and sphere."""
    fcl = pytest.importorskip("fcl")
    model = DEFAULT_MODEL
    rng = np.random.default_rng(7)
    q = rng.uniform(LOWER_DEG, UPPER_DEG, size=(300, 3))
    elbow, foretip = elbow_and_foretip(q)
    obstacle = Sphere((20.0, 300.0, -60.0), 60.0)
    obj = fcl.CollisionObject(
        fcl.Sphere(obstacle.radius_mm), fcl.Transform(np.array(obstacle.centre_mm))
    )

    def capsule(a: np.ndarray, b: np.ndarray, radius: float) -> float:
        d = b - a
        cap = fcl.CollisionObject(
            fcl.Capsule(radius, float(np.linalg.norm(d))),
            fcl.Transform(rotation_z_to(d), (a + b) / 2),
        )
        return float(fcl.distance(cap, obj, fcl.DistanceRequest(), fcl.DistanceResult()))

    def gripper(c: np.ndarray) -> float:
        ball = fcl.CollisionObject(fcl.Sphere(model.gripper_radius_mm), fcl.Transform(c))
        return float(fcl.distance(ball, obj, fcl.DistanceRequest(), fcl.DistanceResult()))

    ref = np.array(
        [
            min(
                capsule(np.zeros(3), e, model.upper_arm_radius_mm),
                capsule(e, f, model.forearm_radius_mm),
                gripper(f),
            )
            for e, f in zip(elbow, foretip, strict=True)
        ]
    )
    sampled = sampled_clearance_mm(q, [obstacle], model)
    gap = ref > 0.5  # fcl reports no depth for overlaps: compare the gaps, and the contacts
    assert gap.sum() > 100 and (~gap).sum() > 10
    assert np.all(sampled[gap] >= ref[gap] - 1e-3)
    assert np.all(sampled[gap] <= ref[gap] + SAMPLING_SLACK_MM)
    assert np.all(sampled[ref <= 0.0] <= SAMPLING_SLACK_MM)
