"""The overhead camera: a back-lit grey image of the bench with obstacle and arm silhouettes.

§5.2 ends with the cell moved to back lighting: the bench under the camera is a lit
board, so anything between it and the camera is a dark silhouette on a bright,
slightly uneven background.  What the 1990 camera added is reproduced because the
vision pipeline (§5.4) exists to undo it: illumination falling off towards the corners
and across the board (the reason for contrast stretching and reference subtraction),
Gaussian sensor noise, and isolated "spot" pixels (what the median filter removes).

Projection is orthographic (see `cell.camera`): obstacles appear as their top-down
footprint (`footprint_xy` of `cell.obstacles`), the arm as its two capsules and gripper
sphere seen from above.  Silhouettes are filled with `cv2.fillPoly` (anti-aliased, with
fixed-point sub-pixel vertices through its `shift` argument) on a `supersample`×
finer mask and area-averaged down, so edge pixels carry partial coverage and a
silhouette's area is right to ~2 % and its centroid to ~0.01 px (anti-aliased filling
alone widens every edge by ~0.6 px).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from cell.camera import CameraCalibration
from cell.robot import RobotModel, as_configurations, elbow_and_foretip

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

_SHIFT_BITS = 8
"""Fractional bits of the fixed-point vertices handed to cv2.fillPoly (1/256 px)."""


FINE_MASK_PX = 700_000
"""Target size of the supersampled silhouette mask (256 × 160 × 4² ≈ 655 k)."""


class Footprinted(Protocol):
    """Anything with a top-down silhouette: every obstacle of `cell.obstacles`."""

    def footprint_xy(self, n: int = 64) -> FloatArray:
        """Silhouette polygon in bench mm, shape (N, 2)."""
        ...


@dataclass(frozen=True, slots=True)
class CameraNoise:
    """Everything that makes a frame imperfect: lighting, sensor noise, spots (§5.2, §5.4).

    Grey levels are 0..255.  Defaults give a frame like a back-lit board seen through a
    vidicon: ~200 in the centre falling to ~150 in the far corners, silhouettes at ~35.

    Args:
        background_level: background grey at the image centre.
        dark_level: grey of a fully covered pixel (the back light blocked).
        vignetting: fractional fall-off of the background at the image corners.
        gradient: fractional fall-off from one side of the image to the other.
        gradient_angle_deg: direction of that fall-off in the image (0 = along +u).
        sensor_sigma: standard deviation of the Gaussian sensor noise, grey levels.
        spot_fraction: fraction of pixels replaced by a black or white "spot".
        footprint_vertices: vertices asked of each obstacle's `footprint_xy`.
    """

    background_level: float = 200.0
    dark_level: float = 35.0
    vignetting: float = 0.15
    gradient: float = 0.1
    gradient_angle_deg: float = 30.0
    sensor_sigma: float = 3.0
    spot_fraction: float = 0.001
    footprint_vertices: int = 64

    def __post_init__(self) -> None:
        if not 0.0 <= self.dark_level < self.background_level <= 255.0:
            raise ValueError(
                "need 0 <= dark_level < background_level <= 255, got "
                f"dark_level={self.dark_level}, background_level={self.background_level}"
            )
        for name in ("vignetting", "gradient"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not (math.isfinite(self.sensor_sigma) and self.sensor_sigma >= 0.0):
            raise ValueError(f"sensor_sigma must be >= 0, got {self.sensor_sigma}")
        if not 0.0 <= self.spot_fraction <= 1.0:
            raise ValueError(f"spot_fraction must be in [0, 1], got {self.spot_fraction}")
        if self.footprint_vertices < 3:
            raise ValueError(f"footprint_vertices must be >= 3, got {self.footprint_vertices}")

    @classmethod
    def clean(cls) -> CameraNoise:
        """Even lighting and no noise: for tests that need exact grey levels."""
        return cls(vignetting=0.0, gradient=0.0, sensor_sigma=0.0, spot_fraction=0.0)


def _circle_xy(centre_xy: FloatArray, radius_mm: float, n: int) -> FloatArray:
    """n points on a circle in the bench plane. Shape (n, 2)."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return centre_xy + radius_mm * np.stack([np.cos(a), np.sin(a)], axis=1)


def stadium_xy(p0_xy: FloatArray, p1_xy: FloatArray, radius_mm: float, n: int = 48) -> FloatArray:
    """Top view of a capsule from p0 to p1: the convex hull of its two end circles. Shape (N, 2)."""
    ends = np.concatenate([_circle_xy(p0_xy, radius_mm, n), _circle_xy(p1_xy, radius_mm, n)])
    hull = cv2.convexHull(ends.astype(np.float32))
    return np.asarray(hull, dtype=np.float64).reshape(-1, 2)


class Camera:
    """Renders frames of the bench as the overhead camera sees it.

    One random generator per camera: a sequence of frames is reproducible for a seed.

    Args:
        calibration: resolution and placement.
        noise: lighting and noise.
        seed: seed of the noise generator.
        model: robot model whose radii, less `margin_mm`, give the arm's silhouette.
        margin_mm: the safety margin included in the model radii (§3.6: 10 mm).
        supersample: mask oversampling factor for anti-aliased, area-true edges; None
            chooses 4 at the original resolution and less for large images, keeping the
            fine mask near `FINE_MASK_PX` pixels (render time stays a few ms).
    """

    def __init__(
        self,
        calibration: CameraCalibration | None = None,
        noise: CameraNoise | None = None,
        seed: int = 0,
        *,
        model: RobotModel | None = None,
        margin_mm: float = 10.0,
        supersample: int | None = None,
    ) -> None:
        self.calibration = CameraCalibration() if calibration is None else calibration
        if supersample is None:
            pixels = self.calibration.width_px * self.calibration.height_px
            supersample = max(1, min(4, round(math.sqrt(FINE_MASK_PX / pixels))))
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.noise = CameraNoise() if noise is None else noise
        m = RobotModel() if model is None else model
        self.arm_radii_mm = tuple(
            max(r - margin_mm, 0.0)
            for r in (m.upper_arm_radius_mm, m.forearm_radius_mm, m.gripper_radius_mm)
        )
        self.supersample = supersample
        self._rng = np.random.default_rng(seed)
        self._background = self._illumination()

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (rows, columns)."""
        return (self.calibration.height_px, self.calibration.width_px)

    def _illumination(self) -> npt.NDArray[np.float32]:
        """Background grey per pixel: centre level, radial vignetting, linear gradient."""
        h, w = self.shape
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        un = (u + 0.5) / w * 2.0 - 1.0  # −1 … 1 across the image
        vn = (v + 0.5) / h * 2.0 - 1.0
        n = self.noise
        radial = 1.0 - n.vignetting * (un**2 + vn**2) / 2.0
        a = math.radians(n.gradient_angle_deg)
        ramp = 1.0 - n.gradient * (1.0 + un * math.cos(a) + vn * math.sin(a)) / 2.0
        background: npt.NDArray[np.float32] = (n.background_level * radial * ramp).astype(
            np.float32
        )
        return background

    def _polygons_px(
        self, obstacles: Iterable[Footprinted], q_deg: npt.ArrayLike | None
    ) -> list[FloatArray]:
        """Every silhouette polygon in (u, v) pixel coordinates."""
        n = self.noise.footprint_vertices
        polygons_mm = [np.asarray(o.footprint_xy(n), dtype=np.float64) for o in obstacles]
        if q_deg is not None:
            q = as_configurations(q_deg)
            if q.shape[0] != 1:
                raise ValueError(f"render takes one arm configuration, got {q.shape[0]}")
            elbow, tip = elbow_and_foretip(q)
            origin = np.zeros(2)
            r_upper, r_fore, r_grip = self.arm_radii_mm
            polygons_mm += [
                stadium_xy(origin, elbow[0, :2], r_upper),
                stadium_xy(elbow[0, :2], tip[0, :2], r_fore),
                _circle_xy(tip[0, :2], r_grip, 48),
            ]
        for p in polygons_mm:
            if p.ndim != 2 or p.shape[1] != 2 or not np.isfinite(p).all():
                raise ValueError(
                    f"a silhouette must be a finite (N, 2) polygon, got shape {p.shape}"
                )
        # An empty footprint (the bench itself) casts no silhouette.
        return [self.calibration.mm_to_px(p) for p in polygons_mm if len(p)]

    def coverage(
        self, obstacles: Iterable[Footprinted], q_deg: npt.ArrayLike | None = None
    ) -> npt.NDArray[np.float32]:
        """Fraction of each pixel hidden from the back light, 0..1, shape (H, W); noise-free."""
        h, w = self.shape
        s = self.supersample
        mask: npt.NDArray[np.uint8] = np.zeros((h * s, w * s), dtype=np.uint8)
        polygons = self._polygons_px(obstacles, q_deg)
        if polygons:
            # Pixel centres at integers: a fine pixel's centre k maps to coarse (k + 0.5)/s − 0.5.
            fixed = [
                np.round(((p + 0.5) * s - 0.5) * (1 << _SHIFT_BITS)).astype(np.int32)
                for p in polygons
            ]
            # One polygon per call: fillPoly with several polygons fills by even-odd parity,
            # which would punch holes where two silhouettes overlap.
            for pts in fixed:
                cv2.fillPoly(mask, [pts], 255, cv2.LINE_AA, _SHIFT_BITS)
        if s > 1:
            mask = np.asarray(cv2.resize(mask, (w, h), interpolation=cv2.INTER_AREA), np.uint8)
        coverage: npt.NDArray[np.float32] = mask.astype(np.float32) / np.float32(255.0)
        return coverage

    def render(self, obstacles: Iterable[Footprinted], q_deg: npt.ArrayLike | None = None) -> Image:
        """One frame, uint8 (H, W): lit background, dark silhouettes, sensor and spot noise.

        Args:
            obstacles: what stands on the bench (anything with `footprint_xy`).
            q_deg: the arm's configuration (3,), or None to leave the arm out of the picture.
        """
        n = self.noise
        cov = self.coverage(obstacles, q_deg)
        img = self._background * (1.0 - cov) + np.float32(n.dark_level) * cov
        if n.sensor_sigma > 0.0:
            noise = self._rng.standard_normal(img.shape, dtype=np.float32)
            img += noise * np.float32(n.sensor_sigma)
        if n.spot_fraction > 0.0:
            count = int(self._rng.binomial(img.size, n.spot_fraction))
            flat = img.reshape(-1)
            where = self._rng.integers(0, img.size, size=count)
            flat[where] = self._rng.choice(np.array([0.0, 255.0], np.float32), size=count)
        frame: Image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return frame
