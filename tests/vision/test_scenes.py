"""Must show: on frames the sim renders for every shipped scene, every obstacle is found,
named correctly and placed within 5 mm; unshipped shapes are unknown with infinite height;
two obstacles are told apart; the arm in view is not reported."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cell.camera import CameraCalibration
from cell.obstacles import Box, Cylinder, Obstacle, Sphere
from cell.scene import load_scene, parse_scene
from services.vision.config import VisionConfig
from services.vision.core import detect_image
from services.vision.templates import UNKNOWN, load_templates
from sim.camera import Camera
from tests.vision.helpers import REPO, SCENES, calibrated_core, empty_frames, feed

SEEN_AS = {"unknown": "beer can upright"}
"""scenes/unknown_height.toml is a 60 mm upright cylinder whose height the *scene* leaves
unknown; from above it is the beer can's silhouette, and that is what the camera can say."""


def visible(obstacle: Obstacle, calibration: CameraCalibration) -> bool:
    """Whether an obstacle shows a silhouette in the camera's field (the §6.6 point object
    has none; the static camera post and plinth stand outside the field)."""
    poly = obstacle.footprint_xy(64)
    if len(poly) < 3:
        return False
    x, y = poly[:, 0], poly[:, 1]
    area_mm2 = 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))
    return area_mm2 > 1.0 and bool(calibration.covers_xy(poly).any())


@pytest.mark.parametrize("resolution", [(256, 160), (640, 480)], ids=["256x160", "640x480"])
@pytest.mark.parametrize("scene_path", SCENES, ids=lambda p: str(p.relative_to(REPO / "scenes")))
def test_every_shipped_scene(
    scene_path: Path, resolution: tuple[int, int], cfg: VisionConfig
) -> None:
    calibration = CameraCalibration().for_resolution(*resolution)
    camera = Camera(calibration, seed=5)
    scene = load_scene(scene_path)
    truth = [o for o in scene.obstacles if visible(o, calibration)]
    detections, _ = detect_image(camera.render(scene.obstacles), cfg, empty_frames(camera, 1)[0])
    assert len(detections) == len(truth), [d.name for d in detections]
    for obstacle in truth:
        assert isinstance(obstacle, Box | Cylinder)
        centre = np.asarray(obstacle.centre_mm)
        nearest = min(
            detections, key=lambda d: float(np.hypot(*(np.asarray(d.centre_mm) - centre)))
        )
        assert nearest.name == SEEN_AS.get(obstacle.name, obstacle.name)
        assert np.hypot(*(np.asarray(nearest.centre_mm) - centre)) < 5.0
        assert nearest.error < cfg.recognition.unknown_error
        # The recognised model stands where the object stands, with the template's size.
        assert np.hypot(*(np.asarray(nearest.model.centre_mm) - centre)) < 5.0


def test_shipped_scenes_cover_every_template(cfg: VisionConfig) -> None:
    names = {o.name for p in SCENES for o in load_scene(p).obstacles}
    assert {t.name for t in load_templates(cfg.recognition.templates_path)} <= names


@pytest.mark.parametrize(
    "stranger",
    [
        Sphere(centre_mm=(40.0, 300.0, -175.0), radius_mm=50.0, name="ball"),
        Box(centre_mm=(-60.0, 330.0), size_mm=(200.0, 20.0, 20.0), yaw_deg=35.0, name="rod"),
        Cylinder(centre_mm=(100.0, 280.0), diameter_mm=130.0, height_mm=20.0, name="plate"),
    ],
    ids=lambda o: o.name,
)
def test_unshipped_shape_is_unknown_with_infinite_height(
    stranger, camera: Camera, cfg: VisionConfig
) -> None:
    detections, _ = detect_image(camera.render([stranger]), cfg, empty_frames(camera, 1)[0])
    assert len(detections) == 1
    d = detections[0]
    assert d.name == UNKNOWN
    assert d.error > cfg.recognition.unknown_error
    assert isinstance(d.model, Cylinder) and math.isinf(d.model.height_mm)
    # The minimum bounding cylinder holds the whole silhouette.
    footprint = stranger.footprint_xy(256)
    gap = np.hypot(*(footprint - np.asarray(d.model.centre_mm)).T)
    assert gap.max() <= d.model.diameter_mm / 2.0 + 1e-6


@pytest.mark.parametrize("name", ["unknown_prism", "unknown_l_shape"])
def test_unknown_scenario_objects(name: str, camera: Camera, cfg: VisionConfig) -> None:
    """The scenarios' strangers (a triangular prism; an L of two touching boxes, one region)."""
    scenario = tomllib.loads((REPO / "scenarios" / f"{name}.toml").read_text())
    obstacles = parse_scene({"obstacle": [e["add"] for e in scenario["event"]]}).obstacles
    detections, _ = detect_image(camera.render(obstacles), cfg, empty_frames(camera, 1)[0])
    assert [d.name for d in detections] == [UNKNOWN]
    model = detections[0].model
    assert isinstance(model, Cylinder) and math.isinf(model.height_mm)
    for o in obstacles:
        gap = np.hypot(*(o.footprint_xy(256) - np.asarray(model.centre_mm)).T)
        assert gap.max() <= model.diameter_mm / 2.0 + 1e-6


def test_two_obstacles_told_apart(camera: Camera, cfg: VisionConfig) -> None:
    scene = load_scene(REPO / "scenes" / "two_obstacles.toml")
    detections, _ = detect_image(camera.render(scene.obstacles), cfg, empty_frames(camera, 1)[0])
    assert sorted(d.name for d in detections) == sorted(o.name for o in scene.obstacles)


@pytest.mark.parametrize("dx_mm", [-60.0, 60.0], ids=["upper-left", "upper-right"])
def test_one_obstacle_above_and_beside_another(
    dx_mm: float, camera: Camera, cfg: VisionConfig
) -> None:
    """Figs 5.11–5.12: column ranges overlap, rows do not; both are found and recognised."""
    lower = Cylinder(
        centre_mm=(0.0, 230.0), diameter_mm=60.0, height_mm=140.0, name="beer can upright"
    )
    upper = Box(centre_mm=(dx_mm, 330.0), size_mm=(110.0, 55.0, 35.0), name="matchbox flat")
    detections, _ = detect_image(camera.render([lower, upper]), cfg, empty_frames(camera, 1)[0])
    by_name = {d.name: d for d in detections}
    assert set(by_name) == {"beer can upright", "matchbox flat"}
    for o in (lower, upper):
        assert np.hypot(*(np.asarray(by_name[o.name].centre_mm) - o.centre_mm)) < 5.0
    u0, _, w, _ = by_name["matchbox flat"].region.bbox_px
    u1, _, w1, _ = by_name["beer can upright"].region.bbox_px
    assert max(u0, u1) < min(u0 + w, u1 + w1), "the test needs overlapping column ranges"


def test_arm_in_view_is_not_reported(camera: Camera, cfg: VisionConfig) -> None:
    """The arm over the bench, beside a can: with its State known, only the can is reported."""
    can = Cylinder(
        centre_mm=(150.0, 330.0), diameter_mm=60.0, height_mm=140.0, name="beer can upright"
    )
    q_deg = (100.0, 20.0, 150.0)
    assert camera.calibration.work_area_contains(q_deg)[0]
    core = calibrated_core(cfg, camera)
    core.arm_state(q_deg, now_s=0.0)
    results = feed(core, camera, [can], cfg.events.debounce_frames, t0=10.0, q_deg=q_deg)
    assert results[0].arm_hidden_px > 500
    assert [d.name for d in results[-1].detections] == ["beer can upright"]
    change = results[-1].change
    assert change is not None and [d.name for d in change.detections] == ["beer can upright"]


def test_arm_alone_is_not_reported_and_unmasked_it_would_be(
    camera: Camera, cfg: VisionConfig
) -> None:
    q_deg = (90.0, 10.0, 140.0)
    core = calibrated_core(cfg, camera)
    core.arm_state(q_deg, now_s=0.0)
    masked = feed(core, camera, [], 2, t0=10.0, q_deg=q_deg)
    assert all(not r.detections for r in masked)
    # The same frames with no State: the arm is a (big, unknown) object — the mask matters.
    detections, _ = detect_image(camera.render([], q_deg), cfg, empty_frames(camera, 1)[0])
    assert detections and detections[0].name == UNKNOWN


def test_seeded_random_placements_are_named_and_placed(cfg: VisionConfig) -> None:
    """Every template's object at random positions (and yaws) inside the field."""
    rng = np.random.default_rng(42)
    camera = Camera(seed=9)
    empty = empty_frames(camera, 1)[0]
    x_min, x_max, y_min, y_max = camera.calibration.bounds_mm
    for t in load_templates(cfg.recognition.templates_path):
        for _ in range(4):
            x, y = rng.uniform(x_min + 90, x_max - 90), rng.uniform(y_min + 90, y_max - 90)
            if t.shape == "cylinder":
                o: Obstacle = Cylinder((x, y), t.diameter_mm, t.height_mm, name=t.name)
            elif t.shape == "lying-cylinder":
                axis = "x" if rng.random() < 0.5 else "y"
                o = Cylinder((x, y), t.diameter_mm, t.length_mm, axis=axis, name=t.name)
            else:
                size = (t.length_mm, t.width_mm, t.height_mm)
                o = Box((x, y), size, yaw_deg=float(rng.uniform(-90, 90)), name=t.name)
            (d,) = detect_image(camera.render([o]), cfg, empty)[0]
            assert d.name == t.name, (o, d.name, d.error)
            assert np.hypot(*(np.asarray(d.centre_mm) - (x, y))) < 5.0
