"""Low- and high-level vision (§5.2, §5.4, §5.5): a grey frame in, measured regions out.

    calibration scan   §5.2: empty-bench frames → the reference (per-pixel median) and
                       the background noise level
    contrast stretch   §5.2 (I − Imin)·255/(Imax − Imin) with Imax = the reference at
                       each pixel, so the empty bench becomes 255 however the light falls
    subtraction        stretched reference (255) − stretched frame: dark objects on the
                       back-lit bench become bright, the bench 0
    median filter      §5.4b(iii), 3×3: removes spot noise without blurring edges
    threshold          §5.4c
    array reduction    §5.4d: connected components; each object is processed inside its
                       own bounding box only
    edges + features   §5.5: area, perimeter, diameter, compactness, thinness, in mm

Everything is OpenCV or numpy on whole arrays.  Pixel coordinates are (u, v) =
(column, row) with integer values at pixel centres, as `CameraCalibration.px_to_mm`
takes them.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.distance import pdist

from services.vision.config import PipelineConfig

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
Mask = npt.NDArray[np.bool_]

_CORNERS_PX = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
"""A pixel's corners relative to its centre."""
_POLY_EPSILON_PX = 0.5
"""approxPolyDP tolerance: removes the half-pixel staircase of a digitised edge."""


class PixelMapping(Protocol):
    """What the pipeline needs of `cell.camera.CameraCalibration`."""

    @property
    def width_px(self) -> int: ...

    @property
    def height_px(self) -> int: ...

    def px_to_mm(self, uv: npt.ArrayLike) -> FloatArray: ...

    def mm_to_px(self, xy: npt.ArrayLike) -> FloatArray: ...


class FrameError(ValueError):
    """A frame the pipeline cannot use (wrong size, wrong type); `reason` is the counter name."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


@dataclass(frozen=True, slots=True)
class Features:
    """The five template parameters of §5.5 (fixed-size parameters), in mm.

    Args:
        area_mm2: pixels of the object × the area of one pixel.
        perimeter_mm: length of the object's edge (outer boundary plus any holes).
        diameter_mm: the largest distance between two edge points.
        compactness: perimeter² / area (4π for a disc, 16 for a square).
        thinness_per_mm: diameter / area.
    """

    area_mm2: float
    perimeter_mm: float
    diameter_mm: float
    compactness: float
    thinness_per_mm: float

    @classmethod
    def from_measures(cls, area_mm2: float, perimeter_mm: float, diameter_mm: float) -> Features:
        """Derive the two ratios the way §5.5 defines them."""
        return cls(
            area_mm2=area_mm2,
            perimeter_mm=perimeter_mm,
            diameter_mm=diameter_mm,
            compactness=perimeter_mm**2 / area_mm2,
            thinness_per_mm=diameter_mm / area_mm2,
        )

    def vector(self) -> FloatArray:
        """The parameters as an array, in field order. Shape (5,)."""
        return np.array(
            [
                self.area_mm2,
                self.perimeter_mm,
                self.diameter_mm,
                self.compactness,
                self.thinness_per_mm,
            ]
        )

    def as_dict(self) -> dict[str, float]:
        """For JSON and TOML."""
        return dict(zip(FEATURE_NAMES, (float(v) for v in self.vector()), strict=True))


FEATURE_NAMES: tuple[str, ...] = (
    "area_mm2",
    "perimeter_mm",
    "diameter_mm",
    "compactness",
    "thinness_per_mm",
)


@dataclass(frozen=True, slots=True)
class Region:
    """One object found in a frame.

    Args:
        bbox_px: (u0, v0, width, height) of the reduced array (§5.4d).
        area_px: pixel count.
        centre_mm: centroid of the region in mm.
        features: §5.5 parameters.
        hull_mm: convex hull of the region's pixel squares in mm, shape (k, 2): every
            pixel of the object lies inside it.
        circle_mm: minimum enclosing circle of the hull: (x, y, radius).
        rect_mm: minimum-area rectangle of the hull: (x, y, long side, short side, yaw of
            the long side in degrees, in (−90, 90]).
        margin_mm: how far the true silhouette may reach beyond the region's pixels: edge
            pixels less than `threshold` covered are dropped, and the median filter rounds
            off sharp corners by up to its radius; a conservative model adds this.
    """

    bbox_px: tuple[int, int, int, int]
    area_px: int
    centre_mm: tuple[float, float]
    features: Features
    hull_mm: FloatArray
    circle_mm: tuple[float, float, float]
    rect_mm: tuple[float, float, float, float, float]
    margin_mm: float = 0.0


@dataclass(frozen=True, eq=False)
class Reference:
    """The result of the calibration scan (§5.2).

    Args:
        image: the empty bench, raw grey levels (per-pixel median of the scan), shape (H, W).
        black_level: grey of a pixel whose back light is fully blocked (Imin of the stretch).
        noise_px: the worst dark-pixel count any scan frame still showed.
        i_min: lowest grey of the scan (reported, as the 1990 tally).
        i_max: highest grey of the scan.
    """

    image: Image
    black_level: int
    noise_px: int = 0
    i_min: int = 0
    i_max: int = 255

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the frames this reference fits."""
        return (int(self.image.shape[0]), int(self.image.shape[1]))

    @cached_property
    def _gain(self) -> npt.NDArray[np.float32]:
        """255 / (Imax − Imin) per pixel: the stretch with the empty bench as Imax."""
        span = np.maximum(
            self.image.astype(np.float32) - np.float32(self.black_level), np.float32(1.0)
        )
        return np.asarray(np.float32(255.0) / span, np.float32)

    def stretch(self, frame: Image) -> Image:
        """§5.2 I_new = (I − Imin)·255 / (Imax − Imin), with Imax the bench under each pixel.

        The 1990 stretch used one Imax for the whole scene and then subtracted the
        reference to cancel uneven lighting; taking Imax per pixel does both in one step,
        so the stretched empty bench is 255 everywhere however the light falls off.
        """
        lifted = frame.astype(np.float32) - np.float32(self.black_level)
        return np.asarray(np.clip(lifted * self._gain, 0.0, 255.0), np.uint8)


def as_gray(frame: npt.ArrayLike) -> Image:
    """Coerce a frame to 2-D uint8 grey; colour frames (BGR/BGRA) are converted.

    Raises:
        FrameError: not an image.
    """
    img = np.asarray(frame)
    if img.dtype != np.uint8:
        raise FrameError("bad-type", f"frames must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(img, code)
    if img.ndim != 2:
        raise FrameError(
            "bad-shape", f"frames must be (H, W) grey or (H, W, 3) colour, got {img.shape}"
        )
    return np.ascontiguousarray(img)


def check_size(img: Image, shape: tuple[int, int]) -> Image:
    """The image itself if it is (height, width) = `shape`.

    Raises:
        FrameError: "wrong-size".
    """
    if img.shape != shape:
        raise FrameError(
            "wrong-size", f"frame is {img.shape[1]}x{img.shape[0]}, expected {shape[1]}x{shape[0]}"
        )
    return img


def bench_window_px(calibration: PixelMapping, cfg: PipelineConfig) -> int:
    """`bench_window_mm` in pixels of this camera (odd, at least 3)."""
    pts = calibration.px_to_mm(np.array([[0.0, 0.0], [1.0, 1.0]]))
    pitch_mm = float(np.min(np.abs(pts[1] - pts[0])))
    return int(cfg.bench_window_mm / pitch_mm) // 2 * 2 + 1


def calibration_scan(
    frames: Sequence[npt.ArrayLike],
    cfg: PipelineConfig,
    window_px: int,
    *,
    expect_empty: bool = True,
) -> Reference:
    """§5.2: an initial scan gives the reference (the empty bench) and the noise level.

    The reference is the per-pixel median of the scan frames, median-filtered, so spot
    noise in any one frame does not enter it.  The scan should show an empty bench; where
    it did not (something already stood there, or the arm passed), the pixels darker than
    the bench level around them (a grey closing over `window_px`) are replaced by that
    level, so the object is seen from the first frame instead of becoming part of the
    bench.  The noise level is the largest dark-pixel count any scan frame still shows on
    the rest (the §3.4 background noise).

    Args:
        frames: the scan.
        cfg: pipeline settings.
        window_px: see `bench_window_px`.
        expect_empty: False for a lone image with objects in it (`detect` without a
            reference): the repair is then the method, not a warning.

    Raises:
        ValueError: no frames, or frames of different sizes.
    """
    if not frames:
        raise ValueError("the calibration scan needs at least one empty-bench frame")
    stack = np.stack([as_gray(f) for f in frames])
    image = np.median(stack, axis=0).astype(np.uint8)
    if cfg.median_ksize > 1:
        image = cv2.medianBlur(image, cfg.median_ksize)
    kernel = np.ones((window_px, window_px), np.uint8)
    bench = np.asarray(
        cv2.morphologyEx(image, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_REPLICATE), np.uint8
    )
    occupied = segment(image, Reference(image=bench, black_level=cfg.black_level), cfg)
    occupied = cv2.dilate(occupied.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    if occupied.any():
        log.log(
            logging.WARNING if expect_empty else logging.DEBUG,
            "calibration scan: %d px were not empty bench; the bench level around them is used",
            int(np.count_nonzero(occupied)),
        )
        image = np.where(occupied, bench, image)
    partial = Reference(image=image, black_level=cfg.black_level)
    noise = max(int(np.count_nonzero(segment(f, partial, cfg) & ~occupied)) for f in stack)
    i_min, i_max = int(stack.min()), int(stack.max())
    log.info(
        "calibration scan: %d frame(s), grey %d..%d, noise %d px", len(stack), i_min, i_max, noise
    )
    return Reference(
        image=image, black_level=cfg.black_level, noise_px=noise, i_min=i_min, i_max=i_max
    )


def segment(frame: npt.ArrayLike, ref: Reference, cfg: PipelineConfig) -> Mask:
    """Stretch, subtract from the (stretched, all-white) reference, median-filter, threshold.

    Returns:
        Shape (H, W) bool: True where at least `threshold`/255 of the back light is blocked.

    Raises:
        FrameError: the frame's size differs from the reference's.
    """
    img = check_size(as_gray(frame), ref.shape)
    diff = cv2.subtract(np.full_like(img, 255), ref.stretch(img))
    if cfg.median_ksize > 1:
        diff = cv2.medianBlur(diff, cfg.median_ksize)
    return diff > cfg.threshold


class RegionFinder:
    """Array reduction and feature extraction for one camera calibration.

    Args:
        calibration: pixel ↔ mm mapping of the camera.
        cfg: pipeline settings (min_area_px).
    """

    def __init__(self, calibration: PixelMapping, cfg: PipelineConfig) -> None:
        self.calibration = calibration
        self.cfg = cfg
        centre = np.array([calibration.width_px / 2.0, calibration.height_px / 2.0])
        pts = calibration.px_to_mm(np.stack([centre, centre + [1.0, 0.0], centre + [0.0, 1.0]]))
        jac = np.stack([pts[1] - pts[0], pts[2] - pts[0]], axis=1)
        self.pixel_area_mm2 = float(abs(np.linalg.det(jac)))
        self.pitch_mm = float(np.mean(np.linalg.norm(jac, axis=0)))
        diagonal_mm = float(np.linalg.norm(jac.sum(axis=1)))
        self.margin_mm = (cfg.median_ksize // 2 + 1) * diagonal_mm

    def find(self, mask: Mask) -> list[Region]:
        """Every region of at least `min_area_px` pixels, largest first."""
        binary = np.ascontiguousarray(mask, dtype=np.uint8)
        _, labels, stats, centroids = cv2.connectedComponentsWithStats(binary, connectivity=8)
        keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= self.cfg.min_area_px) + 1
        keep = keep[np.argsort(-stats[keep, cv2.CC_STAT_AREA], kind="stable")]
        labels_i32 = np.asarray(labels, np.int32)
        return [self._measure(labels_i32, stats[i], centroids[i], int(i)) for i in keep]

    def _measure(
        self,
        labels: npt.NDArray[np.int32],
        stat: npt.NDArray[np.int32],
        centroid: FloatArray,
        label: int,
    ) -> Region:
        u0, v0, w, h, area_px = (int(x) for x in stat[:5])
        # §5.4d: only the reduced array around the object is examined, padded by one pixel
        # so that the object's edge lies inside it.
        pu0, pv0 = max(u0 - 1, 0), max(v0 - 1, 0)
        roi = (labels[pv0 : v0 + h + 1, pu0 : u0 + w + 1] == label).astype(np.uint8)
        contours, hierarchy = cv2.findContours(
            roi, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE, offset=(pu0, pv0)
        )
        perimeter_mm = sum(
            self._edge_length_mm(c, is_hole=bool(hierarchy[0][i][3] >= 0))
            for i, c in enumerate(contours)
        )
        outer = np.concatenate([c for i, c in enumerate(contours) if hierarchy[0][i][3] < 0])
        hull_px = cv2.convexHull(outer).reshape(-1, 2).astype(np.float64)
        corners_px = (hull_px[:, np.newaxis, :] + _CORNERS_PX[np.newaxis, :, :]).reshape(-1, 2)
        corners_mm = self.calibration.px_to_mm(corners_px).astype(np.float32)
        hull_mm = cv2.convexHull(corners_mm).reshape(-1, 2).astype(np.float64)
        diameter_mm = float(pdist(hull_mm).max())
        area_mm2 = area_px * self.pixel_area_mm2
        (cx, cy), radius = cv2.minEnclosingCircle(hull_mm.astype(np.float32))
        centre = self.calibration.px_to_mm(np.asarray(centroid, dtype=np.float64).reshape(1, 2))[0]
        return Region(
            bbox_px=(u0, v0, w, h),
            area_px=area_px,
            centre_mm=(float(centre[0]), float(centre[1])),
            features=Features.from_measures(area_mm2, perimeter_mm, diameter_mm),
            hull_mm=hull_mm,
            circle_mm=(float(cx), float(cy), float(radius)),
            rect_mm=min_area_rect(hull_mm),
            margin_mm=self.margin_mm,
        )

    def _edge_length_mm(self, contour: npt.NDArray[np.int32], *, is_hole: bool) -> float:
        """One boundary's length in mm (§5.5 perimeter).

        The contour runs through the centres of the edge pixels, half a pixel inside the
        true edge of an outer boundary (outside for a hole); Steiner's formula for a curve
        offset by d adds 2πd, so ±π·pitch corrects it.
        """
        poly = cv2.approxPolyDP(contour, _POLY_EPSILON_PX, closed=True).reshape(-1, 2)
        pts = self.calibration.px_to_mm(poly.astype(np.float64))
        length = float(np.linalg.norm(pts - np.roll(pts, 1, axis=0), axis=1).sum())
        return max(length + (-np.pi if is_hole else np.pi) * self.pitch_mm, 0.0)


def min_area_rect(points_mm: FloatArray) -> tuple[float, float, float, float, float]:
    """cv2.minAreaRect as (x, y, long side, short side, yaw of the long side in (−90, 90])."""
    rect = cv2.minAreaRect(np.asarray(points_mm, dtype=np.float32))
    box = cv2.boxPoints(rect).astype(np.float64)
    e1, e2 = box[1] - box[0], box[2] - box[1]
    n1, n2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    edge, long_side, short_side = (e1, n1, n2) if n1 >= n2 else (e2, n2, n1)
    yaw = float(np.degrees(np.arctan2(edge[1], edge[0])))
    yaw = yaw - 180.0 if yaw > 90.0 else yaw + 180.0 if yaw <= -90.0 else yaw
    return (float(rect[0][0]), float(rect[0][1]), long_side, short_side, yaw)
