"""The arm's silhouette under the camera, so that it is never taken for an obstacle (§3.4c).

The 1990 cell stopped looking while the controller said ROBOT-ENTERING.  We go further:
the controller's State messages carry the arm's configuration, so the arm's collision
model (two capsules and the gripper sphere, cell.robot.RobotModel) is projected straight
down through the camera calibration and only those pixels are hidden; obstacles
elsewhere in the picture stay visible while the arm works above them.

The telemetry lags the picture (a State message is ~70 ms old, and the controller may
pause it for longer), so the arm can show a little outside its predicted silhouette.
Because it moves continuously and by less than its own width between reports, that
part always touches the predicted silhouette: `leakage` finds the dark blobs outside
the mask that touch it, and the picture holds those too.  This keeps the arm out of
the picture's memory — once arm pixels were remembered, they came back as a phantom
"unknown" object wherever the mask later covered them (seen near the field's edge and
while the arm held still over a remembered piece of itself).

Seen from above a capsule is a stadium (the convex hull of its two end circles); the
polygons are built in mm, mapped to pixels and filled with cv2.fillPoly (sub-pixel
vertices), so anisotropic pixels cost nothing.  Several configurations (the arm between
two State messages) give the union of their silhouettes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from cell.camera import CameraCalibration
from cell.robot import RobotModel, elbow_and_foretip

Mask = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]

_CIRCLE_POINTS = 48
_SHIFT_BITS = 4
"""Fractional bits of the fixed-point vertices handed to cv2.fillPoly (1/16 px)."""
_RIM_KERNEL = np.ones((3, 3), np.uint8)
"""A blob one pixel from the mask touches it (8-connected)."""


def _circle(centre_xy: FloatArray, radius_mm: float) -> FloatArray:
    a = np.linspace(0.0, 2.0 * np.pi, _CIRCLE_POINTS, endpoint=False)
    return centre_xy + radius_mm * np.stack([np.cos(a), np.sin(a)], axis=1)


def _stadium(p0_xy: FloatArray, p1_xy: FloatArray, radius_mm: float) -> FloatArray:
    """Top view of a capsule: the convex hull of its two end circles. Shape (N, 2) mm."""
    ends = np.concatenate([_circle(p0_xy, radius_mm), _circle(p1_xy, radius_mm)])
    return np.asarray(cv2.convexHull(ends.astype(np.float32)), np.float64).reshape(-1, 2)


class ArmMasker:
    """Pixels covered by the arm's top-down silhouette for given configurations.

    Args:
        calibration: the camera's pixel ↔ mm mapping.
        model: capsule and sphere radii (margin included).
        margin_mm: extra width, for the lag between the State message and the frame.
    """

    def __init__(self, calibration: CameraCalibration, model: RobotModel, margin_mm: float) -> None:
        self.calibration = calibration
        self.shape = (calibration.height_px, calibration.width_px)
        # Half a pixel diagonal more, so a pixel the silhouette only clips is hidden too,
        # and the inscribed polygon's shortfall on a circle.
        half_px = 0.5 * math.hypot(calibration.mm_per_px_x, calibration.mm_per_px_y)
        chord = 1.0 / math.cos(math.pi / _CIRCLE_POINTS)
        self._radii = tuple(
            (r + margin_mm + half_px) * chord
            for r in (model.upper_arm_radius_mm, model.forearm_radius_mm, model.gripper_radius_mm)
        )

    def mask(self, q_deg: npt.ArrayLike) -> Mask:
        """Shape (H, W): True where the arm may be seen at any of the configurations (n, 3)."""
        elbows, tips = elbow_and_foretip(q_deg)
        upper_r, fore_r, grip_r = self._radii
        origin = np.zeros(2)
        polygons = []
        for elbow, tip in zip(elbows[:, :2], tips[:, :2], strict=True):
            polygons += [
                _stadium(origin, elbow, upper_r),
                _stadium(elbow, tip, fore_r),
                _circle(tip, grip_r),
            ]
        scale = float(1 << _SHIFT_BITS)
        fixed = [np.rint(self.calibration.mm_to_px(p) * scale).astype(np.int32) for p in polygons]
        out = np.zeros(self.shape, np.uint8)
        for pts in fixed:  # one at a time: several polygons in one call fill by parity
            cv2.fillPoly(out, [pts], 1, cv2.LINE_8, _SHIFT_BITS)
        return out.astype(np.bool_)


def leakage(dark: Mask, hidden: Mask) -> Mask:
    """Dark pixels outside `hidden` in blobs (8-connected) that touch it: the part of the
    arm the lagging telemetry did not cover.  An obstacle touching the arm's silhouette
    is held with it, i.e. seen as it was before the arm came (never made to vanish)."""
    outside = (dark & ~hidden).astype(np.uint8)
    count, labels = cv2.connectedComponents(outside, connectivity=8)
    if count <= 1:
        return np.zeros_like(hidden)
    rim = cv2.dilate(hidden.astype(np.uint8), _RIM_KERNEL).astype(np.bool_) & (outside == 1)
    touching = np.zeros(count, dtype=np.bool_)
    touching[labels[rim]] = True
    touching[0] = False
    return np.asarray(touching[labels])


STALE_MIN_VISIBLE_PX = 20
"""A remembered blob is judged by its part outside the held pixels only if it has this many."""
STALE_FRACTION = 0.5
"""... and is stale when less than this fraction of that part is still dark in the frame."""


def stale_memory(memory: Mask, live: Mask, held: Mask) -> Mask:
    """Held pixels whose remembered blob has gone: the part of the blob (8-connected, in the
    picture's memory) that lies outside `held` is in view, and in this frame it is mostly
    no longer dark — the object moved or was taken away while the arm covered the rest of
    it.  Holding that rest would leave a piece of the old object behind, a phantom that
    follows the arm's silhouette until the arm moves off it (seen in the fault campaign:
    "unknown" objects 24–40 mm from a can that glided away under the arm)."""
    count, labels = cv2.connectedComponents(memory.astype(np.uint8), connectivity=8)
    if count <= 1:
        return np.zeros_like(held)
    visible = memory & ~held
    shown = np.bincount(labels[visible], minlength=count)
    still = np.bincount(labels[visible & live], minlength=count)
    gone = (shown >= STALE_MIN_VISIBLE_PX) & (still < STALE_FRACTION * shown)
    gone[0] = False
    return np.asarray(gone[labels]) & held
