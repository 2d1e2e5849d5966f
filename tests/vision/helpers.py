"""Helpers for the vision tests: sim-rendered and cv2-drawn frames, a calibrated core."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from cell.obstacles import Obstacle
from services.vision.config import VisionConfig
from services.vision.core import FrameResult, VisionCore, build_recogniser
from services.vision.pipeline import Image
from sim.camera import Camera

REPO = Path(__file__).resolve().parents[2]
SCENES = sorted((REPO / "scenes").rglob("*.toml"))


def empty_frames(camera: Camera, n: int) -> list[Image]:
    """n frames of the empty bench (the §5.2 calibration scan)."""
    return [camera.render([]) for _ in range(n)]


def calibrated_core(cfg: VisionConfig, camera: Camera) -> VisionCore:
    """A VisionCore that has already seen its calibration scan."""
    core = VisionCore(cfg, camera.calibration, build_recogniser(cfg))
    for i, frame in enumerate(empty_frames(camera, cfg.camera.calibration_frames)):
        assert core.process(frame, frame_t=float(i)) is None
    assert core.reference is not None
    return core


def feed(
    core: VisionCore,
    camera: Camera,
    obstacles: Sequence[Obstacle],
    n: int,
    t0: float,
    q_deg: Sequence[float] | None = None,
) -> list[FrameResult]:
    """Render and process n frames of one scene, times t0, t0 + 1, ..."""
    results = []
    for i in range(n):
        result = core.process(camera.render(obstacles, q_deg), frame_t=t0 + i, now_s=0.0)
        assert result is not None
        results.append(result)
    return results


def drawn_bench(shape: tuple[int, int] = (160, 256), level: int = 190) -> Image:
    """A back-lit bench drawn with cv2: bright, slightly uneven, with a little noise."""
    h, w = shape
    ramp = np.linspace(0.85, 1.0, w, dtype=np.float32)[np.newaxis, :]
    img = np.broadcast_to(level * ramp, shape).astype(np.float32)
    noise = np.random.default_rng(3).normal(0.0, 2.0, shape).astype(np.float32)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def save_png(path: Path, image: Image) -> Path:
    """Write an image for the CLI and folder-source tests."""
    assert cv2.imwrite(str(path), image)
    return path
