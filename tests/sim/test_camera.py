"""sim.camera: back-lit frames measured with real OpenCV (threshold, median, moments)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from cell.camera import CameraCalibration
from cell.obstacles import Box, Cylinder, Polyhedron, Sphere
from cell.scene import load_scene
from sim.camera import Camera, CameraNoise
from sim.scenario import load_scenario

CAL = CameraCalibration()
ROOT = Path(__file__).resolve().parents[2]
SCENES = sorted((ROOT / "scenes").rglob("*.toml"))
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


def dark_mask(img: np.ndarray, noise: CameraNoise) -> np.ndarray:
    """What a vision pipeline would do: median against spots, threshold halfway."""
    smooth = cv2.medianBlur(img, 3)
    level = (noise.dark_level + noise.background_level * 0.7) / 2.0
    _, mask = cv2.threshold(smooth, level, 255, cv2.THRESH_BINARY_INV)
    return mask


def centroid_px(mask: np.ndarray) -> tuple[float, float]:
    m = cv2.moments(mask, binaryImage=True)
    assert m["m00"] > 0, "nothing dark in the image"
    return (m["m10"] / m["m00"], m["m01"] / m["m00"])


@pytest.mark.parametrize(
    "obstacle",
    [
        Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="can"),
        Cylinder(centre_mm=(-101.3, 222.2), diameter_mm=40.0, height_mm=50.0),
        Box(centre_mm=(150.7, 380.1), size_mm=(60.0, 60.0, 60.0), yaw_deg=20.0),
        Sphere(centre_mm=(-180.0, 300.0, -150.0), radius_mm=35.0),
    ],
)
def test_centroid_lands_where_the_calibration_puts_it(obstacle: object) -> None:
    noise = CameraNoise()
    img = Camera(CAL, noise, seed=3).render([obstacle])
    assert img.dtype == np.uint8 and img.shape == (160, 256)
    u, v = centroid_px(dark_mask(img, noise))
    lo, hi = obstacle.bounds()  # type: ignore[attr-defined]
    expect = CAL.mm_to_px([(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0])
    assert math.hypot(u - expect[0], v - expect[1]) < 2.0
    # Noise-free coverage is far better than the 2-pixel requirement.
    cov = Camera(CAL, CameraNoise.clean()).coverage([obstacle])
    m = cv2.moments(cov)
    assert math.hypot(m["m10"] / m["m00"] - expect[0], m["m01"] / m["m00"] - expect[1]) < 0.1


def test_silhouette_area_is_true() -> None:
    can = Cylinder(centre_mm=(12.3, 300.4), diameter_mm=60.0, height_mm=140.0)
    cov = Camera(CAL, CameraNoise.clean()).coverage([can])
    area_mm2 = float(cov.sum()) * CAL.mm_per_px_x * CAL.mm_per_px_y
    assert area_mm2 == pytest.approx(math.pi * 30.0**2, rel=0.03)


def test_back_lit_frame_is_bright_and_uneven_with_dark_silhouettes() -> None:
    noise = CameraNoise(sensor_sigma=0.0, spot_fraction=0.0)
    img = Camera(CAL, noise).render(
        [Cylinder(centre_mm=(0.0, 300.0), diameter_mm=60.0, height_mm=140.0)]
    )
    centre_bg = img[10:20, 120:136].mean()
    corners = [img[:5, :5].mean(), img[:5, -5:].mean(), img[-5:, :5].mean(), img[-5:, -5:].mean()]
    assert centre_bg > 150 and max(corners) < centre_bg - 5 and np.ptp(corners) > 3
    u, v = CAL.mm_to_px([0.0, 300.0])
    assert abs(float(img[round(v), round(u)]) - noise.dark_level) <= 1


def test_sensor_and_spot_noise() -> None:
    noise = CameraNoise(vignetting=0.0, gradient=0.0, sensor_sigma=4.0, spot_fraction=0.01)
    img = Camera(CAL, noise, seed=1).render([]).astype(np.float64)
    spots = (img == 0) | (img == 255)
    assert 0.5 * 0.01 * img.size < spots.sum() < 1.5 * 0.01 * img.size
    assert np.std(img[~spots]) == pytest.approx(4.0, rel=0.1)
    # The median filter removes the spots, as §5.4 found.
    med = cv2.medianBlur(img.astype(np.uint8), 3)
    assert ((med < 100) | (med == 255)).sum() < 5


def test_seeded_and_reproducible() -> None:
    obs = [Cylinder(centre_mm=(0.0, 300.0), diameter_mm=60.0, height_mm=140.0)]
    a = Camera(CAL, CameraNoise(), seed=7)
    b = Camera(CAL, CameraNoise(), seed=7)
    first = a.render(obs)
    assert np.array_equal(first, b.render(obs))
    assert not np.array_equal(first, a.render(obs))  # the next frame has fresh noise
    assert not np.array_equal(Camera(CAL, CameraNoise(), seed=8).render(obs), first)


def test_arm_under_the_camera_appears_and_away_does_not() -> None:
    cam = Camera(CAL, CameraNoise.clean())
    over = (90.0, 30.0, 120.0)
    assert CAL.work_area_contains(over)[0]
    dark_px = cam.coverage([], over).sum()
    assert dark_px > 500  # a forearm 100 mm wide and more in view
    assert cam.coverage([], (-90.0, 30.0, 120.0)).sum() == 0.0
    # The arm's silhouette is where the fore-tip is.
    from cell.robot import elbow_and_foretip

    _, tip = elbow_and_foretip(over)
    u, v = CAL.mm_to_px(tip[0, :2])
    img = Camera(CAL, CameraNoise()).render([], over)
    assert img[round(v), round(u)] < 80


def test_overlapping_silhouettes_have_no_hole() -> None:
    a = Box(centre_mm=(0.0, 300.0), size_mm=(80.0, 80.0, 50.0))
    b = Box(centre_mm=(20.0, 300.0), size_mm=(80.0, 80.0, 50.0))
    cov = Camera(CAL, CameraNoise.clean()).coverage([a, b])
    u, v = CAL.mm_to_px([10.0, 300.0])
    assert cov[round(v), round(u)] == pytest.approx(1.0)
    area_mm2 = float(cov.sum()) * CAL.mm_per_px_x * CAL.mm_per_px_y
    assert area_mm2 == pytest.approx(100.0 * 80.0, rel=0.03)


@pytest.mark.parametrize("size", [(64, 40), (256, 160), (640, 480), (1024, 768)])
def test_any_resolution(size: tuple[int, int]) -> None:
    cal = CAL.for_resolution(*size)
    noise = CameraNoise()
    obstacle = Cylinder(centre_mm=(-50.0, 330.0), diameter_mm=60.0, height_mm=140.0)
    img = Camera(cal, noise, seed=2).render([obstacle])
    assert img.shape == (size[1], size[0])
    u, v = centroid_px(dark_mask(img, noise))
    expect = cal.mm_to_px([-50.0, 330.0])
    # Two pixels of the original camera, expressed at this resolution.
    assert abs(u - expect[0]) < 2.0 * size[0] / 256 and abs(v - expect[1]) < 2.0 * size[1] / 160


def test_unknown_shape_polyhedron_renders_its_hull() -> None:
    prism = Polyhedron(
        vertices_mm=np.array(
            [
                [-40, 260, -225],
                [40, 260, -225],
                [0, 330, -225],
                [-40, 260, -145],
                [40, 260, -145],
                [0, 330, -145],
            ],
            dtype=np.float64,
        )
    )
    cov = Camera(CAL, CameraNoise.clean()).coverage([prism])
    area_mm2 = float(cov.sum()) * CAL.mm_per_px_x * CAL.mm_per_px_y
    assert area_mm2 == pytest.approx(0.5 * 80 * 70, rel=0.04)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="dark_level"):
        CameraNoise(dark_level=220.0)
    with pytest.raises(ValueError, match="spot_fraction"):
        CameraNoise(spot_fraction=2.0)
    with pytest.raises(ValueError, match="one arm configuration"):
        Camera().render([], [[0, 0, 180], [90, 0, 180]])


def footprint_centroid_mm(obstacle: Any) -> tuple[tuple[float, float], float]:
    """Centroid and area of the obstacle's footprint polygon, in bench mm (no rendering)."""
    m = cv2.moments(np.asarray(obstacle.footprint_xy(), np.float32))
    if abs(m["m00"]) < 1.0:
        return (math.nan, math.nan), 0.0
    return (m["m10"] / m["m00"], m["m01"] / m["m00"]), abs(m["m00"])


def check_silhouettes(cam: Camera, obstacles: tuple[Any, ...], q_deg: Any = None) -> None:
    """Every blob in the noisy frame is within 2 px of where the calibration puts its obstacles.

    Obstacles wholly in the field are checked; one wholly outside must leave no trace; a blob
    that touches an obstacle only partly in view is cut by the image edge and not checked.
    """
    cal = cam.calibration
    img = cam.render(obstacles, q_deg)
    mask = cv2.threshold(cv2.medianBlur(img, 3), 110, 255, cv2.THRESH_BINARY_INV)[1]
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask)
    members: dict[int, list[tuple[np.ndarray, float]]] = {}
    partial: list[Any] = []
    for o in obstacles:
        c_mm, area = footprint_centroid_mm(o)
        if area < 1.0:
            continue  # a point object (§6.6) has no silhouette
        inside = cal.covers_xy(np.asarray(o.footprint_xy()))
        if not inside.all():
            if inside.any() or cam.coverage([o]).max() > 0.0:
                partial.append(o)
            continue
        uv = cal.mm_to_px(c_mm)
        label = int(labels[round(uv[1]), round(uv[0])])
        assert label > 0, f"{o.name} is not dark at its centre"
        members.setdefault(label, []).append((uv, area))
    cut = cam.coverage(partial) > 0.5 if partial else np.zeros(labels.shape, bool)
    for label in range(1, count):
        if stats[label, cv2.CC_STAT_AREA] <= 20 or cut[labels == label].any():
            continue  # a noise speck the median left, or a silhouette the edge cuts
        assert label in members, f"a blob at {centroids[label]} belongs to no obstacle"
        uvs = np.array([uv for uv, _ in members[label]])
        weights = np.array([a for _, a in members[label]])
        expect = (uvs * weights[:, None]).sum(axis=0) / weights.sum()
        assert math.dist(centroids[label], expect) < 2.0


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_every_scene_renders_its_obstacles_where_they_are(path: Path) -> None:
    """Every shipped scene file: each silhouette within 2 px of where the calibration puts it."""
    scene = load_scene(path)
    check_silhouettes(Camera(CAL, CameraNoise(), seed=11), scene.obstacles)


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_scenario_renders_its_obstacles_where_they_are(path: Path) -> None:
    """At the start and at each event's end the silhouettes are where the obstacles are."""
    sc = load_scenario(path)
    cam = Camera(sc.camera.calibration, sc.camera.noise, seed=sc.seed)
    for t in sorted({0.0, *(ev.end_s for ev in sc.events)}):
        check_silhouettes(cam, sc.obstacles_at(t))


def test_scenes_ship() -> None:
    assert len(SCENES) >= 5 and len(SCENARIOS) >= 5


def test_the_bench_casts_no_silhouette() -> None:
    from cell.obstacles import HalfSpace

    cov = Camera(CAL, CameraNoise.clean()).coverage([HalfSpace()])
    assert cov.max() == 0.0


def test_the_arm_is_never_in_the_picture_unless_work_area_contains_says_so() -> None:
    """The contract between the controller (ROBOT-ENTERING) and vision: no unannounced arm."""
    rng = np.random.default_rng(42)
    q = rng.uniform([-150, -30, 90], [150, 110, 180], size=(400, 3))
    cam = Camera(CAL, CameraNoise.clean(), supersample=1)
    seen = np.array([cam.coverage([], qi).max() > 0.0 for qi in q])
    announced = CAL.work_area_contains(q)
    assert not np.any(seen & ~announced)
    assert seen.sum() > 50  # the sample does put the arm under the camera
