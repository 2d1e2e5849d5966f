"""The exact transform's compiled kernel (cell/kernel.py): its supporting half-spaces
contain the obstacle and are tight outside it (plane distance = signed distance), its
signed distances are the obstacle models', and a box it certifies CLEAR is clear."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from cell import kernel
from cell.collision import radii_mm
from cell.cspace import blocked_units, enclosing_sphere
from cell.grid import JointGrid
from cell.obstacles import Box, Cylinder, HalfSpace, Obstacle, Polyhedron, Slice, Sphere
from cell.reference import sampled_blocked_units
from cell.robot import RobotModel

SHAPES: list[Obstacle] = [
    Sphere((20.0, 300.0, -100.0), 40.0),
    Box((-30.0, 280.0), (110.0, 55.0, 35.0), yaw_deg=25.0),
    Cylinder((10.0, 310.0), 60.0, 140.0),
    Cylinder((0.0, 250.0), 60.0, 140.0, axis="x"),
    Polyhedron(((0, 200, -225), (80, 200, -225), (0, 280, -225), (0, 200, -120), (60, 260, -150))),
]


def _inside_samples(obstacle: Obstacle, rng: np.random.Generator) -> np.ndarray:
    lo, hi = obstacle.bounds()
    p = rng.uniform(lo, hi, size=(20000, 3))
    return p[obstacle.signed_distance(p) <= 0.0]


@pytest.mark.parametrize("obstacle", SHAPES, ids=lambda o: type(o).__name__)
def test_half_space_contains_the_obstacle_and_is_tight_outside(obstacle: Obstacle) -> None:
    rng = np.random.default_rng(7)
    lo, hi = obstacle.bounds()
    x = rng.uniform(lo - 150.0, hi + 150.0, size=(500, 3))
    n, b = kernel.support_planes(kernel.encode(obstacle), x)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    inside = _inside_samples(obstacle, rng)
    assert inside.shape[0] > 100
    # every sampled point of the solid lies in every half-space
    assert (inside @ n.T - b[None, :]).max() <= 1e-6
    sd = obstacle.signed_distance(x)
    out = sd > 1.0
    plane = np.sum(n * x, axis=1) - b
    assert np.all(plane <= sd + 1e-6)  # never above the distance (the certificate is sound)
    np.testing.assert_allclose(plane[out], sd[out], atol=1e-3)  # and tight outside


def test_slice_and_polyhedron_transform_conservatively() -> None:
    """A Slice is transformed as the union of its convex pieces; a polyhedron uses the
    numerical gradient: both without false-CLEAR units against the brute force."""
    grid = JointGrid(10.0)
    model = RobotModel()
    for obstacles in ([Slice(60.0, 100.0, 250.0, 330.0, 120.0)], [SHAPES[-1]]):
        ref = sampled_blocked_units(obstacles, grid, model, per_axis=3)
        ours = blocked_units(obstacles, grid, model)
        assert ref.any() and not (ref & ~ours).any()
        assert (ours & ~ref).sum() / ours.sum() < 0.25


def _vec3(values: npt.ArrayLike) -> kernel.Vec3:
    """Three Python floats, as `kernel.transform` passes them: numba compiles (and caches)
    `classify_box` once per argument signature, so every call here uses the same types."""
    x, y, z = np.asarray(values, dtype=np.float64).tolist()
    return x, y, z


@pytest.mark.parametrize("obstacle", SHAPES[:4], ids=lambda o: type(o).__name__)
def test_boxes_proven_clear_are_clear_everywhere(obstacle: Obstacle) -> None:
    """classify_box's CLEAR (half-space + first-order + Taylor remainder) holds at every
    sampled configuration of random joint boxes, from 0.1° to 16° wide, and a box whose
    attained clearance is <= 0 is never CLEAR."""
    from cell.collision import clearance_mm

    rng = np.random.default_rng(11)
    n = 3000
    lim_lo, lim_hi = np.array([-150.0, -30.0, 90.0]), np.array([150.0, 110.0, 180.0])
    # base angles towards the obstacle, so that many boxes are near it
    lo_b, hi_b = obstacle.bounds()
    phi = np.degrees(np.arctan2((lo_b[1] + hi_b[1]) / 2, (lo_b[0] + hi_b[0]) / 2))
    centre = rng.uniform(lim_lo, lim_hi, size=(n, 3))
    centre[:, 0] = phi + rng.uniform(-30.0, 30.0, size=n)
    half = rng.uniform(0.05, 8.0, size=(n, 3))
    lo, hi = np.maximum(centre - half, lim_lo), np.minimum(centre + half, lim_hi)
    model = RobotModel()
    sphere = enclosing_sphere(obstacle)
    geom, (x, y, z) = kernel.encode(obstacle), _vec3(sphere.centre_mm)
    bounding, radii = (x, y, z, float(sphere.radius_mm)), _vec3(radii_mm(model))
    clear, attained = np.zeros(n, dtype=np.bool_), np.empty(n)
    for r, (box_lo, box_hi) in enumerate(zip(np.radians(lo), np.radians(hi), strict=True)):
        lo_rad, hi_rad = _vec3(box_lo), _vec3(box_hi)
        clear[r], _, attained[r], _, _ = kernel.classify_box(
            geom, bounding, radii, lo_rad, hi_rad, lo_rad, hi_rad, (False, False, False)
        )
    s = np.linspace(0.0, 1.0, 4)
    frac = np.stack(np.meshgrid(s, s, s, indexing="ij"), axis=-1).reshape(-1, 3)
    q = lo[:, None, :] + frac[None] * (hi - lo)[:, None, :]
    gap = clearance_mm(q.reshape(-1, 3), [obstacle], model).reshape(n, -1)
    assert 0 < clear.sum() < n and (gap.min(axis=1) <= 0.0).any()
    assert (gap[clear] > 0.0).all()
    assert np.isinf(attained[clear]).all() and (attained <= 0.0).any()


@pytest.mark.parametrize("obstacle", [*SHAPES, HalfSpace()], ids=lambda o: type(o).__name__)
def test_the_kernels_signed_distance_is_the_models(obstacle: Obstacle) -> None:
    """One geometry, two implementations (numpy for the models, compiled for the kernel):
    they must agree everywhere, inside and out."""
    rng = np.random.default_rng(3)
    lo, hi = obstacle.bounds()
    lo, hi = np.maximum(lo, -600.0), np.minimum(hi, 600.0)
    x = rng.uniform(lo - 100.0, hi + 100.0, size=(2000, 3))
    ours = kernel.signed_distances(kernel.encode(obstacle), x)
    np.testing.assert_allclose(ours, obstacle.signed_distance(x), atol=1e-9)


def test_encode_refuses_a_slice() -> None:
    with pytest.raises(TypeError, match="convex"):
        kernel.encode(Slice(60.0, 100.0, 250.0, 330.0, 120.0))
