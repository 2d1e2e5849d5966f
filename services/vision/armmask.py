"""The arm's silhouette under the camera, so that it is never taken for an obstacle (§3.4c).

The 1990 cell stopped looking while the controller said ROBOT-ENTERING.  We go further:
the controller's State messages carry the arm's configuration, so the arm's collision
model (two capsules and the gripper sphere, cell.robot.RobotModel) is projected straight
down through the camera calibration and only those pixels are hidden; obstacles
elsewhere in the picture stay visible while the arm works above them.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cell.camera import CameraCalibration
from cell.robot import RobotModel, elbow_and_foretip

Mask = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


def _segment_distance(points: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance of points (n, 2) to the segment a–b in the plane. Shape (n,)."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(points)) if denom == 0.0 else np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return np.asarray(np.linalg.norm(points - (a + t[:, np.newaxis] * ab), axis=1), np.float64)


class ArmMasker:
    """Pixels covered by the arm's top-down silhouette for a given configuration.

    Args:
        calibration: the camera's pixel ↔ mm mapping.
        model: capsule and sphere radii (margin included).
        margin_mm: extra width, for the lag between the State message and the frame.
    """

    def __init__(self, calibration: CameraCalibration, model: RobotModel, margin_mm: float) -> None:
        self.shape = (calibration.height_px, calibration.width_px)
        v, u = np.mgrid[0 : calibration.height_px, 0 : calibration.width_px]
        self._xy_mm = calibration.px_to_mm(
            np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        )
        # Half a pixel diagonal more, so a pixel the silhouette only clips is hidden too.
        half_px = 0.5 * float(np.hypot(calibration.mm_per_px_x, calibration.mm_per_px_y))
        pad = margin_mm + half_px
        self._radii = (
            model.upper_arm_radius_mm + pad,
            model.forearm_radius_mm + pad,
            model.gripper_radius_mm + pad,
        )

    def mask(self, q_deg: npt.ArrayLike) -> Mask:
        """Shape (H, W): True where the arm may be seen at configuration `q_deg` (3,)."""
        elbow, tip = (p[0, :2] for p in elbow_and_foretip(q_deg))
        origin = np.zeros(2)
        upper_r, fore_r, grip_r = self._radii
        hidden = _segment_distance(self._xy_mm, origin, elbow) <= upper_r
        hidden |= _segment_distance(self._xy_mm, elbow, tip) <= fore_r
        hidden |= np.linalg.norm(self._xy_mm - tip, axis=1) <= grip_r
        return hidden.reshape(self.shape)
