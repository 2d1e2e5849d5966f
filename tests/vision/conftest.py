"""Fixtures for the vision tests: the real camera model and the shipped configuration."""

from __future__ import annotations

import pytest

from cell.camera import CameraCalibration
from services.vision.config import VisionConfig
from sim.camera import Camera


@pytest.fixture
def cfg() -> VisionConfig:
    """The shipped defaults."""
    return VisionConfig()


@pytest.fixture
def calibration() -> CameraCalibration:
    """The cell's camera at 256 x 160 (§5.3c)."""
    return CameraCalibration()


@pytest.fixture
def camera(calibration: CameraCalibration) -> Camera:
    """The sim's back-lit camera with its default lighting and noise."""
    return Camera(calibration, seed=11)
