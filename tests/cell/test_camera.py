"""CameraCalibration: the pixel ↔ bench mapping, the field, and the arm-over-field test."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cell.camera import CameraCalibration
from cell.robot import RobotModel, elbow_and_foretip

CAL = CameraCalibration()


def test_defaults_follow_the_dissertation() -> None:
    assert (CAL.width_px, CAL.height_px) == (256, 160)
    assert CAL.field_mm == pytest.approx((473.6, 248.0))
    assert CAL.bounds_mm == pytest.approx((-236.8, 236.8, 170.0, 418.0))
    lo, hi = CAL.base_angle_range_deg()
    assert 30.0 <= lo <= 40.0 and 140.0 <= hi <= 150.0


def test_pixel_corners_and_axes() -> None:
    # Pixel (0, 0) is at the smallest X and the largest Y; u runs along +X, v along −Y.
    corners = CAL.px_to_mm([[-0.5, -0.5], [255.5, 159.5]])
    np.testing.assert_allclose(corners, [[-236.8, 418.0], [236.8, 170.0]], atol=1e-9)
    centre = CAL.px_to_mm([0.0, 0.0])
    np.testing.assert_allclose(centre, [-236.8 + 0.925, 418.0 - 0.775])
    step = CAL.px_to_mm([[10.0, 20.0], [11.0, 21.0]])
    np.testing.assert_allclose(step[1] - step[0], [1.85, -1.55])


def test_dissertation_positions_are_in_view() -> None:
    # §4.9 vertical cylinder, fig 5.13 matchbox, §6.6 point object.
    xy = np.array([[0.0, 310.0], [-5.825, 325.48], [0.0, 210.0]])
    assert CAL.covers_xy(xy).all()
    assert not CAL.covers_xy([[0.0, 160.0], [300.0, 300.0], [0.0, 430.0]]).any()


@given(
    st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)), min_size=1, max_size=20),
    st.integers(1, 2000),
    st.integers(1, 2000),
)
def test_round_trip_any_resolution(points: list[tuple[float, float]], w: int, h: int) -> None:
    cal = CAL.for_resolution(w, h)
    xy = np.array(points)
    np.testing.assert_allclose(cal.px_to_mm(cal.mm_to_px(xy)), xy, atol=1e-6)


def test_for_resolution_keeps_the_field() -> None:
    cal = CAL.for_resolution(640, 480)
    assert cal.field_mm == pytest.approx(CAL.field_mm)
    assert cal.bounds_mm == pytest.approx(CAL.bounds_mm)
    assert cal.mm_per_px_x == pytest.approx(473.6 / 640)
    # The same bench point lands at proportionally the same place in both images.
    p = np.array([[12.0, 300.0]])
    uv_a = (CAL.mm_to_px(p) + 0.5) / [256, 160]
    uv_b = (cal.mm_to_px(p) + 0.5) / [640, 480]
    np.testing.assert_allclose(uv_a, uv_b)


def test_vectorised_shapes() -> None:
    grid = np.zeros((4, 5, 2))
    assert CAL.mm_to_px(grid).shape == (4, 5, 2)
    assert CAL.covers_xy(grid).shape == (4, 5)
    with pytest.raises(ValueError, match="shape"):
        CAL.mm_to_px([1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width_px": 0},
        {"height_px": -3},
        {"mm_per_px_x": 0.0},
        {"mm_per_px_y": float("nan")},
        {"width_px": 2.5},
        {"near_y_mm": float("inf")},
    ],
)
def test_bad_calibration_is_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        CameraCalibration(**kwargs)  # type: ignore[arg-type]


def test_work_area_contains_the_arm_over_the_field() -> None:
    q = np.array(
        [
            [90.0, 30.0, 120.0],  # straight over the middle of the field
            [30.0, 5.0, 100.0],  # §6.6 pick at +30°: the fore-tip is at the field's edge
            [-90.0, 30.0, 120.0],  # behind the robot
            [0.0, 0.0, 180.0],  # park: along +X, well clear of Y ≥ 170
        ]
    )
    inside = CAL.work_area_contains(q)
    assert inside.tolist()[0] is True
    assert inside.tolist()[2:] == [False, False]


def test_work_area_is_conservative_against_an_exact_capsule_distance() -> None:
    """Sampled answer must be True whenever the exact model overlaps the field."""
    rng = np.random.default_rng(42)
    q = rng.uniform([-150, -30, 90], [150, 110, 180], size=(3000, 3))
    model = RobotModel()
    got = CAL.work_area_contains(q, model)
    elbow, tip = elbow_and_foretip(q)
    origin = np.zeros_like(elbow)
    # Dense exact-ish reference: 400 samples per link, no padding.
    t = np.linspace(0.0, 1.0, 401)[None, :, None]
    upper = origin[:, None, :2] + t * (elbow - origin)[:, None, :2]
    fore = elbow[:, None, :2] + t * (tip - elbow)[:, None, :2]
    ref = (
        (CAL.distance_to_field_mm(upper) <= model.upper_arm_radius_mm).any(axis=1)
        | (CAL.distance_to_field_mm(fore) <= model.forearm_radius_mm).any(axis=1)
        | (CAL.distance_to_field_mm(tip[:, :2]) <= model.gripper_radius_mm)
    )
    assert np.all(got[ref]), "a configuration over the field was reported outside"
    assert ref.sum() > 300 and (~ref).sum() > 300
    # ...and not wildly conservative: few extra positives.
    assert (got & ~ref).sum() <= 0.05 * len(q)


def test_work_area_respects_the_model_radii() -> None:
    # Upper arm vertical over the base, fore-tip 130 mm out along θ1 = 90°: 40 mm short of
    # the field's near edge Y = 170, so only the gripper sphere's radius reaches over it.
    q = np.array([[90.0, 90.0, 125.7]])
    _, tip = elbow_and_foretip(q)
    assert 125.0 < tip[0, 1] < 135.0
    thin = RobotModel(upper_arm_radius_mm=0.0, forearm_radius_mm=0.0, gripper_radius_mm=0.0)
    assert not CAL.work_area_contains(q, thin, per_link=64)[0]
    assert CAL.work_area_contains(q)[0]
