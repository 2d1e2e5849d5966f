"""The vision computer's per-frame logic, free of any I/O (so tests drive it frame by frame).

    frame ─▶ calibration scan (first frames) ─▶ segment ─▶ hide the arm ─▶ regions
          ─▶ recognise + model ─▶ movement / debounce ─▶ Change, all-clear

While the arm is under the camera the pixels of its silhouette (and of any dark blob
touching it: the part the lagging telemetry missed, `armmask.leakage`) keep the state
they had before it came (the picture's memory); everywhere else the picture is live.  When the
arm's position is not known (ROBOT-ENTERING without fresh State messages) the whole
picture is held, as the 1990 cell did (§3.4c).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.camera import CameraCalibration
from cell.robot import RobotModel
from services.vision.armmask import ArmMasker, leakage, stale_memory
from services.vision.config import VisionConfig
from services.vision.pipeline import (
    Image,
    Mask,
    Reference,
    RegionFinder,
    as_gray,
    bench_window_px,
    calibration_scan,
    check_size,
    segment,
)
from services.vision.templates import Recogniser, load_templates
from services.vision.tracker import Change, ChangeDetector, Detection

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class FrameResult:
    """What one frame showed.

    Args:
        frame_t: the frame's time (Frame.t).
        detections: every object in view now (not debounced).
        dark_px: dark pixels in the picture (arm hidden), for the all-clear test.
        change: a confirmed change of the picture, to be reported.
        all_clear: the bench has just become empty (dark_px below the noise level).
        arm_hidden_px: pixels hidden because the arm is over them.
        process_s: time taken by the pipeline for this frame.
    """

    frame_t: float
    detections: tuple[Detection, ...]
    dark_px: int
    change: Change | None
    all_clear: bool
    arm_hidden_px: int
    process_s: float


def describe(mask: Mask, finder: RegionFinder, recogniser: Recogniser) -> tuple[Detection, ...]:
    """Regions of a binary picture → named, modelled objects (largest first)."""
    out = []
    for region in finder.find(mask):
        match, model = recogniser.classify(region)
        out.append(Detection(match.name, match.error, region, model))
    return tuple(out)


def build_recogniser(cfg: VisionConfig) -> Recogniser:
    """The recogniser with the configured template file."""
    return Recogniser(
        load_templates(cfg.recognition.templates_path),
        unknown_error=cfg.recognition.unknown_error,
        axis_tolerance_deg=cfg.recognition.axis_tolerance_deg,
    )


def default_calibration(width_px: int, height_px: int) -> CameraCalibration:
    """The cell's camera (§5.3c) sampled at `width_px` × `height_px`."""
    return CameraCalibration().for_resolution(width_px, height_px)


class VisionCore:
    """One camera's processing state: reference, picture memory, reported picture, flags.

    Args:
        cfg: the daemon's configuration.
        calibration: the camera's pixel ↔ mm mapping; its size is the size frames must have.
        recogniser: templates.
        model: robot radii for the arm mask.
        reference: a ready reference (from `camera.reference_file`); None = scan the first frames.
    """

    def __init__(
        self,
        cfg: VisionConfig,
        calibration: CameraCalibration,
        recogniser: Recogniser,
        model: RobotModel | None = None,
        reference: Reference | None = None,
    ) -> None:
        self.cfg = cfg
        self.calibration = calibration
        self.finder = RegionFinder(calibration, cfg.pipeline)
        self.window_px = bench_window_px(calibration, cfg.pipeline)
        self.recogniser = recogniser
        self.masker = ArmMasker(calibration, model or RobotModel(), cfg.events.arm_margin_mm)
        self.detector = ChangeDetector(cfg.events)
        self.stats: Counter[str] = Counter()
        self.reference: Reference | None = None
        self._scan: list[Image] = []
        self._memory: Mask = np.zeros((calibration.height_px, calibration.width_px), dtype=np.bool_)
        self.all_clear = False
        # The last two (receive time, configuration, the controller's reading time) reports,
        # newest first, replaced in one assignment: the loop writes them while a worker
        # thread reads them.
        self._arm_reports: tuple[tuple[float, npt.NDArray[np.float64], float | None], ...] = ()
        self._arm_entering = False
        # the last configuration ever reported (None: no arm reported yet), and when the
        # controller last said it cannot tell where the arm is
        self._arm_last_q: npt.NDArray[np.float64] | None = None
        self._pose_unknown_s = -np.inf
        if reference is not None:
            self._set_reference(reference)

    @property
    def noise_level_px(self) -> int:
        """§3.4 background noise level: the all-clear threshold on the dark-pixel count."""
        scanned = self.reference.noise_px if self.reference is not None else 0
        ev = self.cfg.events
        return max(ev.min_noise_px, int(np.ceil(ev.noise_factor * scanned)))

    def _set_reference(self, reference: Reference) -> None:
        check_size(reference.image, (self.calibration.height_px, self.calibration.width_px))
        self.reference = reference

    def robot_entering(self, q_deg: Sequence[float], now_s: float) -> None:
        """ROBOT-ENTERING: the arm is coming under the camera at about `q_deg`."""
        self._arm_entering = True
        self.arm_state(q_deg, now_s)

    def robot_leaving(self) -> None:
        """ROBOT-LEAVING: the arm has gone; the picture is live everywhere again (even if its
        telemetry then stops: the controller said the arm is clear of the field)."""
        self._arm_entering = False
        self._arm_last_q = None

    def arm_state(self, q_deg: Sequence[float], now_s: float, read_t: float | None = None) -> None:
        """The arm's configuration from the controller's State message, received at `now_s`
        (time.monotonic()); `read_t`: the State's own time (the controller's reading), which
        gives the arm's speed even when reports arrive bunched (a late serial line)."""
        q = np.asarray(q_deg, dtype=np.float64).reshape(3)
        self._arm_reports = ((now_s, q, read_t), *self._arm_reports[:1])
        self._arm_last_q = q

    def arm_pose_unknown(self, now_s: float) -> None:
        """The controller cannot say where the arm is (it calibrates, or its encoders are
        implausible): the whole picture is held while it keeps saying so."""
        self._pose_unknown_s = now_s
        self._arm_reports = ()

    def arm_mask(self, now_s: float) -> Mask | None:
        """Pixels to hold from memory now: the arm's silhouette, everything, or None.

        The arm moves between State messages and frames, so the silhouette covers the last
        two reported configurations and the motion since at the speed between them
        (`_sweep`).  Without a fresh configuration the picture cannot tell the arm from an
        obstacle, so all of it is held (a change is seen late, never invented) while: the
        controller said the arm is entering, or that it cannot tell where the arm is, or
        the arm could be over the camera's field — its last configuration, or where its
        last speed could have taken it since (for at most `state_stale_s` more: its
        telemetry stopped with the arm in view, or heading into it; seen in the fault
        campaign as the arm's own silhouette reported as an obstacle where the idle swing
        enters the field, with its STATE late on a noisy serial line).  Only an arm never
        reported, or last reported clear of the field and not heading into it, leaves the
        picture live.
        """
        stale_s = self.cfg.events.state_stale_s
        reports = self._arm_reports
        fresh = [r for r in reports if now_s - r[0] <= stale_s]
        if fresh:
            q = fresh[0][1]
            configs = q[np.newaxis] if len(fresh) == 1 else _sweep(fresh[0], fresh[1], now_s)
            hidden = self.masker.mask(configs)
            return hidden if hidden.any() else None
        unknown = now_s - self._pose_unknown_s <= stale_s
        if self._arm_last_q is None:
            could_be_in_view = False
        elif len(reports) == 2:
            horizon_s = min(now_s, reports[0][0] + 2.0 * stale_s)  # its last speed, not forever
            could_be_in_view = bool(
                self.masker.mask(_sweep(reports[0], reports[1], horizon_s)).any()
            )
        else:
            could_be_in_view = bool(self.masker.mask(self._arm_last_q).any())
        if self._arm_entering or unknown or could_be_in_view:
            return np.ones_like(self._memory)
        return None

    def process(
        self, frame: npt.ArrayLike, frame_t: float, now_s: float | None = None
    ) -> FrameResult | None:
        """One frame; None while the calibration scan is still collecting frames.

        Raises:
            FrameError: the frame is not a grey image of the camera's size (nothing changes).
        """
        img = check_size(as_gray(frame), (self.calibration.height_px, self.calibration.width_px))
        if self.reference is None:
            self._scan.append(img)
            if len(self._scan) >= self.cfg.camera.calibration_frames:
                self._set_reference(calibration_scan(self._scan, self.cfg.pipeline, self.window_px))
                self._scan = []
            return None
        start = time.perf_counter()
        live = segment(img, self.reference, self.cfg.pipeline)
        arm = self.arm_mask(time.monotonic() if now_s is None else now_s)
        hidden = None
        if arm is None:
            picture = live
        else:
            hidden = arm | leakage(live, arm)
            gone = stale_memory(self._memory, live, hidden)
            # the arm's own pixels of a blob that has gone are empty (live, they show the arm)
            picture = np.where(hidden & ~gone, self._memory, live & ~(gone & arm))
            if gone.any():
                self.stats["stale-memory-frames"] += 1
        self._memory = picture
        detections = describe(picture, self.finder, self.recogniser)
        dark_px = int(np.count_nonzero(picture))
        change = self.detector.update(detections, frame_t)
        empty = not self.detector.reported and dark_px < self.noise_level_px
        newly_clear = empty and not self.all_clear
        if change is not None and change.detections:
            self.all_clear = False
        elif newly_clear:
            self.all_clear = True
        self.stats["frames"] += 1
        return FrameResult(
            frame_t=frame_t,
            detections=detections,
            dark_px=dark_px,
            change=change,
            all_clear=newly_clear,
            arm_hidden_px=0 if hidden is None else int(np.count_nonzero(hidden)),
            process_s=time.perf_counter() - start,
        )


SWEEP_STEP_DEG = 3.0
"""The arm's predicted motion is masked at configurations at most this far apart."""
MAX_SPEED_DEG_S = 120.0
"""No joint of the RM-501 turns faster (sim/PLANT.md: 72 / 67 / 82 °/s at full drive); a speed read
off two reports is clipped to it."""


def _sweep(
    newest: tuple[float, npt.NDArray[np.float64], float | None],
    previous: tuple[float, npt.NDArray[np.float64], float | None],
    now_s: float,
) -> npt.NDArray[np.float64]:
    """Where the arm may be seen now (n, 3): the last two reported configurations and the
    motion from the newest on, at the speed between them, for as long as the newest report
    is old (at least one report interval, as a frame may show the arm that much ahead).
    The speed comes from the reports' own reading times when they have them: reports that
    a late link delivers bunched together would otherwise give no speed, or a wild one."""
    (rx1, q1, t1), (rx0, q0, t0) = newest, previous
    interval = t1 - t0 if t1 is not None and t0 is not None else rx1 - rx0
    if interval <= 0.0:
        return np.stack([q1, q0, 2.0 * q1 - q0])
    rate = np.clip((q1 - q0) / interval, -MAX_SPEED_DEG_S, MAX_SPEED_DEG_S)
    horizon = max(interval, now_s - rx1 + interval)
    ahead = q1 + rate * horizon
    n = max(1, int(np.ceil(np.abs(ahead - q1).max() / SWEEP_STEP_DEG)))
    f = np.linspace(0.0, 1.0, n + 1)[:, np.newaxis]
    return np.vstack([q0[np.newaxis], q1 + f * (ahead - q1)])


def detect_image(
    image: Image,
    cfg: VisionConfig,
    reference: Image | None = None,
    recogniser: Recogniser | None = None,
    arm_deg: Sequence[float] | None = None,
) -> tuple[tuple[Detection, ...], float]:
    """Objects in one image (calibration scaled to its size) and the time taken in s.

    Args:
        image: the frame.
        cfg: pipeline and recognition settings.
        reference: the empty bench; None = the bench level estimated from the image itself.
        recogniser: None = the configured template file.
        arm_deg: the arm's configuration when the image was taken: its silhouette is masked
            out (one image has no earlier picture to fill the mask from, so whatever lies
            under the arm is not seen).
    """
    rec = build_recogniser(cfg) if recogniser is None else recogniser
    start = time.perf_counter()
    img = as_gray(image)
    calibration = default_calibration(img.shape[1], img.shape[0])
    window = bench_window_px(calibration, cfg.pipeline)
    if reference is None:
        ref = calibration_scan([img], cfg.pipeline, window, expect_empty=False)
    else:
        ref = calibration_scan([reference], cfg.pipeline, window)
    finder = RegionFinder(calibration, cfg.pipeline)
    picture = segment(img, ref, cfg.pipeline)
    if arm_deg is not None:
        hidden = ArmMasker(calibration, RobotModel(), cfg.events.arm_margin_mm).mask(arm_deg)
        picture = np.where(hidden, 0, picture).astype(picture.dtype)
    detections = describe(picture, finder, rec)
    return detections, time.perf_counter() - start
