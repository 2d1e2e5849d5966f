"""The overhead camera's calibration: which part of the bench each pixel sees (§5.3c, §6.1).

The camera looks straight down (orthographic model: §5.3c calibrated X and Y with one
constant scale per axis, which is what a camera 0.6 m above the bench with a narrow
field gives to within a pixel).  The field of view is a rectangle on the bench:

* the **horizontal pixel axis u (columns) runs along +X** (front-to-back, 1.85 mm/px),
* the **vertical pixel axis v (rows) runs along −Y** (along the bench, 1.55 mm/px),
* **pixel (0, 0) is the top-left of the image: the smallest X and the largest Y**, i.e.
  the far-left corner as seen from the robot; the robot stands below the image's
  bottom edge.  (u right, v down, camera looking along −Z: a right-handed view from above.)

Why this mapping: §6.1 puts the "camera base" (the back-lit board the camera looks at)
at Y = 170 mm, central on the X axis.  With 256 columns × 1.85 mm = 473.6 mm along X and
160 rows × 1.55 mm = 248 mm along Y, the field spans X ∈ [−236.8, 236.8] mm and
Y ∈ [170, 418] mm: its near corners are at base angles 35.7° and 144.3° and it reaches
to the arm's 380 mm reach, i.e. it "covers base angles ≈ 30°…150°" (docs/ARCHITECTURE.md §3), and
it contains every obstacle position the dissertation quotes (X = 0, Y = 310 in §4.9;
X = −5.8, Y = 325.5 in fig 5.13; X = 0, Y = 210 in §6.6).  The other orientation
(columns along Y) would start at 54° and reach 640 mm, mostly beyond the arm.

Pixel coordinates are continuous with integer values at pixel centres (OpenCV's
convention): the image covers u ∈ [−0.5, W − 0.5], v ∈ [−0.5, H − 0.5].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Self

import numpy as np
import numpy.typing as npt

from cell.robot import FOREARM_MM, UPPER_ARM_MM, RobotModel, link_points

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _as_xy(xy: npt.ArrayLike, what: str) -> FloatArray:
    """Coerce to shape (..., 2) float64; a single point (2,) stays (2,)."""
    a = np.asarray(xy, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise ValueError(f"{what} must have shape (..., 2), got {a.shape}")
    return a


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """Pixel ↔ bench mapping of the overhead camera.

    Args:
        width_px: image columns (256 in the original, §5.2).
        height_px: image rows (160 in the original).
        mm_per_px_x: bench mm per horizontal pixel, along X (§5.3c: 1.85).
        mm_per_px_y: bench mm per vertical pixel, along Y (§5.3c: 1.55).
        centre_x_mm: X of the field's centre line (§6.1: central on the X axis).
        near_y_mm: Y of the field's edge nearest the robot, the camera base (§6.1: 170).
        height_mm: camera above the bench top (§5.6: 0.6 m); documentation for the
            orthographic model, not used in the projection.
    """

    width_px: int = 256
    height_px: int = 160
    mm_per_px_x: float = 1.85
    mm_per_px_y: float = 1.55
    centre_x_mm: float = 0.0
    near_y_mm: float = 170.0
    height_mm: float = 600.0

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("mm_per_px_x", "mm_per_px_y", "height_mm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("centre_x_mm", "near_y_mm"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")

    @property
    def field_mm(self) -> tuple[float, float]:
        """Field of view (along X, along Y) in mm: 473.6 × 248 by default."""
        return (self.width_px * self.mm_per_px_x, self.height_px * self.mm_per_px_y)

    @property
    def bounds_mm(self) -> tuple[float, float, float, float]:
        """The field on the bench as (x_min, x_max, y_min, y_max) in mm."""
        fx, fy = self.field_mm
        x0 = self.centre_x_mm - fx / 2.0
        return (x0, x0 + fx, self.near_y_mm, self.near_y_mm + fy)

    def for_resolution(self, width_px: int, height_px: int) -> Self:
        """The same camera and field of view sampled at another resolution."""
        fx, fy = self.field_mm
        return replace(
            self,
            width_px=width_px,
            height_px=height_px,
            mm_per_px_x=fx / width_px,
            mm_per_px_y=fy / height_px,
        )

    def px_to_mm(self, uv: npt.ArrayLike) -> FloatArray:
        """Pixel coordinates (u column, v row), shape (..., 2) → bench (X, Y) mm, same shape."""
        a = _as_xy(uv, "uv")
        x_min, _, _, y_max = self.bounds_mm
        x = x_min + (a[..., 0] + 0.5) * self.mm_per_px_x
        y = y_max - (a[..., 1] + 0.5) * self.mm_per_px_y
        return np.stack([x, y], axis=-1)

    def mm_to_px(self, xy: npt.ArrayLike) -> FloatArray:
        """Bench (X, Y) mm, shape (..., 2) → pixel coordinates (u, v), same shape (sub-pixel)."""
        a = _as_xy(xy, "xy")
        x_min, _, _, y_max = self.bounds_mm
        u = (a[..., 0] - x_min) / self.mm_per_px_x - 0.5
        v = (y_max - a[..., 1]) / self.mm_per_px_y - 0.5
        return np.stack([u, v], axis=-1)

    def distance_to_field_mm(self, xy: npt.ArrayLike) -> FloatArray:
        """Bench-plane distance from each point to the field rectangle, 0 inside. Shape (...)."""
        a = _as_xy(xy, "xy")
        x_min, x_max, y_min, y_max = self.bounds_mm
        dx = np.maximum(np.maximum(x_min - a[..., 0], a[..., 0] - x_max), 0.0)
        dy = np.maximum(np.maximum(y_min - a[..., 1], a[..., 1] - y_max), 0.0)
        return np.hypot(dx, dy)

    def covers_xy(self, xy: npt.ArrayLike) -> BoolArray:
        """Whether the camera sees each bench point (X, Y) mm (edges included). Shape (...)."""
        covered: BoolArray = self.distance_to_field_mm(xy) == 0.0
        return covered

    def work_area_contains(
        self, q_deg: npt.ArrayLike, model: RobotModel | None = None, per_link: int = 16
    ) -> BoolArray:
        """Whether any part of the arm's collision model is above the camera's field. Shape (n,).

        The capsules and the gripper sphere (model radii, margin included) are sampled as
        spheres along each link (`cell.robot.link_points`); each sphere is widened by half
        the sample spacing so that the union covers the capsule: the answer is never
        "outside" while the model overlaps the field (conservative by ≤ 7 mm at the
        default 16 samples), which is what ROBOT-ENTERING needs.  Height does not matter:
        the camera looks down on everything the arm can reach.

        Args:
            q_deg: configurations, shape (n, 3) or (3,), degrees.
            model: robot model radii; default `RobotModel()`.
            per_link: samples per link.
        """
        m = RobotModel() if model is None else model
        points = link_points(q_deg, per_link)  # (n, 2·per_link + 1, 3)
        radii = np.concatenate(
            [
                np.full(per_link, m.upper_arm_radius_mm),
                [max(m.upper_arm_radius_mm, m.forearm_radius_mm)],
                np.full(per_link - 1, m.forearm_radius_mm),
                [max(m.forearm_radius_mm, m.gripper_radius_mm)],
            ]
        )
        pad_mm = max(UPPER_ARM_MM, FOREARM_MM) / per_link / 2.0
        gap_mm = self.distance_to_field_mm(points[..., :2])  # (n, points)
        inside: BoolArray = np.any(gap_mm <= radii + pad_mm, axis=1)
        return inside

    def base_angle_range_deg(self) -> tuple[float, float]:
        """Base angles θ1 of the field's near corners (35.7°, 144.3° by default), for reports."""
        x_min, x_max, y_min, _ = self.bounds_mm
        return (
            math.degrees(math.atan2(y_min, x_max)),
            math.degrees(math.atan2(y_min, x_min)),
        )
