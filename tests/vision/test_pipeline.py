"""The pipeline on frames drawn with cv2 (back-lit: a bright bench, dark shapes)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cell.camera import CameraCalibration
from services.vision.config import PipelineConfig
from services.vision.pipeline import (
    FrameError,
    RegionFinder,
    as_gray,
    bench_window_px,
    calibration_scan,
    min_area_rect,
    segment,
)
from tests.vision.helpers import drawn_bench

SQUARE = CameraCalibration(mm_per_px_x=1.5, mm_per_px_y=1.5)
"""Square pixels, so that circles drawn in pixels are circles in mm."""
DARK = 30
WINDOW = bench_window_px(CameraCalibration(), PipelineConfig())


@pytest.fixture
def pcfg() -> PipelineConfig:
    return PipelineConfig()


def test_calibration_scan_flattens_uneven_light(pcfg: PipelineConfig) -> None:
    bench = drawn_bench()
    ref = calibration_scan([bench, bench], pcfg, WINDOW)
    assert ref.shape == bench.shape
    assert not segment(bench, ref, pcfg).any()
    # The stretch maps every pixel of the empty bench to (nearly) white, however lit.
    stretched = ref.stretch(bench)
    assert np.percentile(stretched, 1) > 240
    assert ref.i_min < ref.i_max


def test_median_filter_removes_spot_noise(pcfg: PipelineConfig) -> None:
    bench = drawn_bench()
    ref = calibration_scan([bench], pcfg, WINDOW)
    spotted = bench.copy()
    rng = np.random.default_rng(1)
    spotted.reshape(-1)[rng.integers(0, spotted.size, 60)] = 0
    assert not segment(spotted, ref, pcfg).any()
    raw = segment(spotted, ref, PipelineConfig(median_ksize=1))
    assert np.count_nonzero(raw) >= 50


def test_rectangle_features_in_mm(calibration: CameraCalibration, pcfg: PipelineConfig) -> None:
    bench = drawn_bench()
    ref = calibration_scan([bench], pcfg, WINDOW)
    frame = bench.copy()
    u0, v0, w, h = 100, 40, 40, 25  # pixels
    cv2.rectangle(frame, (u0, v0), (u0 + w - 1, v0 + h - 1), DARK, thickness=-1)
    regions = RegionFinder(calibration, pcfg).find(segment(frame, ref, pcfg))
    assert len(regions) == 1
    r = regions[0]
    wx, hy = w * calibration.mm_per_px_x, h * calibration.mm_per_px_y
    f = r.features
    # The 3×3 median takes one pixel off each corner (5 of its 9 neighbours are bench).
    assert r.area_px == w * h - 4
    assert f.area_mm2 == pytest.approx(wx * hy, rel=0.01)
    assert f.perimeter_mm == pytest.approx(2 * (wx + hy), rel=0.03)
    assert f.diameter_mm == pytest.approx(math.hypot(wx, hy), rel=0.02)
    assert f.compactness == pytest.approx(f.perimeter_mm**2 / f.area_mm2)
    assert f.thinness_per_mm == pytest.approx(f.diameter_mm / f.area_mm2)
    centre = calibration.px_to_mm([u0 + (w - 1) / 2, v0 + (h - 1) / 2])
    assert r.centre_mm == pytest.approx(tuple(centre), abs=1e-6)
    assert r.bbox_px == (u0, v0, w, h)
    x, y, long_side, short_side, yaw = r.rect_mm
    assert (long_side, short_side) == pytest.approx((wx, hy), abs=1e-3)
    assert yaw == pytest.approx(0.0, abs=1e-6) or abs(yaw) == pytest.approx(180.0)


def test_disc_and_ring_perimeters(pcfg: PipelineConfig) -> None:
    """A ring's perimeter counts its hole's edge too (§5.7: compactness tells toroids)."""
    bench = drawn_bench()
    ref = calibration_scan([bench], pcfg, WINDOW)
    finder = RegionFinder(SQUARE, pcfg)
    outer_px, inner_px = 30, 12
    disc = bench.copy()
    cv2.circle(disc, (128, 80), outer_px, DARK, thickness=-1, lineType=cv2.LINE_8)
    ring = disc.copy()
    cv2.circle(ring, (128, 80), inner_px, int(bench[80, 128]), thickness=-1)
    (d,) = finder.find(segment(disc, ref, pcfg))
    (r,) = finder.find(segment(ring, ref, pcfg))
    pitch = SQUARE.mm_per_px_x
    r_mm = outer_px * pitch
    assert d.features.area_mm2 == pytest.approx(math.pi * r_mm**2, rel=0.02)
    assert d.features.perimeter_mm == pytest.approx(2 * math.pi * r_mm, rel=0.04)
    assert d.features.diameter_mm == pytest.approx(2 * r_mm, rel=0.03)
    assert d.features.compactness == pytest.approx(4 * math.pi, rel=0.08)
    inner_mm = inner_px * pitch
    assert r.features.perimeter_mm - d.features.perimeter_mm == pytest.approx(
        2 * math.pi * inner_mm, rel=0.1
    )
    assert r.features.compactness > 1.5 * d.features.compactness
    assert r.circle_mm[2] == pytest.approx(d.circle_mm[2])


def test_several_objects_largest_first(
    calibration: CameraCalibration, pcfg: PipelineConfig
) -> None:
    bench = drawn_bench()
    ref = calibration_scan([bench], pcfg, WINDOW)
    frame = bench.copy()
    cv2.rectangle(frame, (20, 20), (60, 50), DARK, -1)
    cv2.circle(frame, (150, 100), 15, DARK, -1)
    cv2.rectangle(frame, (200, 10), (210, 20), DARK, -1)
    cv2.circle(frame, (240, 150), 1, DARK, -1)  # 5 px: below min_area_px, noise
    regions = RegionFinder(calibration, pcfg).find(segment(frame, ref, pcfg))
    assert [r.area_px for r in regions] == sorted((r.area_px for r in regions), reverse=True)
    assert len(regions) == 3


def test_rotated_rectangle_orientation(pcfg: PipelineConfig) -> None:
    bench = drawn_bench()
    frame = bench.copy()
    box = cv2.boxPoints(((128.0, 80.0), (60.0, 20.0), 30.0))
    cv2.fillPoly(frame, [np.rint(box).astype(np.int32)], DARK)
    (r,) = RegionFinder(SQUARE, pcfg).find(
        segment(frame, calibration_scan([bench], pcfg, WINDOW), pcfg)
    )
    _, _, long_side, short_side, yaw = r.rect_mm
    # v runs along −Y, so +30° in the image (v down) is −30° on the bench.
    assert yaw == pytest.approx(-30.0, abs=2.0)
    # The hull of the pixel squares is conservative: up to ~1.5 px more across a slanted edge.
    assert long_side == pytest.approx(60 * 1.5, abs=3 * 1.5)
    assert short_side == pytest.approx(20 * 1.5, abs=3 * 1.5)


def test_min_area_rect_yaw_range() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 10.0], [9.0, 11.0], [-1.0, 1.0]])
    x, y, long_side, short_side, yaw = min_area_rect(pts)
    assert -90.0 < yaw <= 90.0
    assert yaw == pytest.approx(45.0, abs=1e-3)
    assert long_side > short_side


def test_a_lone_image_is_its_own_reference(
    calibration: CameraCalibration, pcfg: PipelineConfig
) -> None:
    frame = drawn_bench()
    cv2.circle(frame, (60, 60), 20, DARK, -1)
    regions = RegionFinder(calibration, pcfg).find(
        segment(frame, calibration_scan([frame], pcfg, WINDOW), pcfg)
    )
    assert len(regions) == 1


def test_bad_frames_raise_frame_error(pcfg: PipelineConfig) -> None:
    bench = drawn_bench()
    ref = calibration_scan([bench], pcfg, WINDOW)
    with pytest.raises(FrameError, match="wrong-size") as err:
        segment(np.zeros((100, 100), np.uint8), ref, pcfg)
    assert err.value.reason == "wrong-size"
    with pytest.raises(FrameError, match="bad-type"):
        as_gray(np.zeros((160, 256), np.float32))
    with pytest.raises(FrameError, match="bad-shape"):
        as_gray(np.zeros((160, 256, 2), np.uint8))
    with pytest.raises(ValueError, match="at least one"):
        calibration_scan([], pcfg, WINDOW)


def test_colour_frames_are_converted(pcfg: PipelineConfig) -> None:
    bench = drawn_bench()
    colour = cv2.cvtColor(bench, cv2.COLOR_GRAY2BGR)
    assert np.array_equal(as_gray(colour), bench)


def test_a_scan_with_an_object_already_there_still_sees_it(
    calibration: CameraCalibration, pcfg: PipelineConfig
) -> None:
    bench = drawn_bench()
    occupied = bench.copy()
    cv2.rectangle(occupied, (100, 40), (139, 79), DARK, -1)
    ref = calibration_scan([occupied, occupied], pcfg, WINDOW)
    assert ref.noise_px == 0
    finder = RegionFinder(calibration, pcfg)
    (r,) = finder.find(segment(occupied, ref, pcfg))
    assert r.area_px == pytest.approx(40 * 40, abs=8)
    assert not segment(bench, ref, pcfg).any()  # taken away: the bench there is bench again


def test_a_dimmer_light_makes_no_objects_and_loses_none(
    calibration: CameraCalibration, pcfg: PipelineConfig
) -> None:
    """The threshold is a fraction of the reference at each pixel: the back light may fall by
    a third since the scan without false objects, and objects keep their size."""
    bench = drawn_bench()
    ref = calibration_scan([bench], pcfg, WINDOW)
    dim = (bench * 0.67).astype(np.uint8)
    assert not segment(dim, ref, pcfg).any()
    cv2.rectangle(dim, (100, 40), (139, 79), DARK, -1)
    (r,) = RegionFinder(calibration, pcfg).find(segment(dim, ref, pcfg))
    assert r.area_px == 40 * 40 - 4
