"""The vision daemon's configuration: a frozen dataclass tree read from TOML.

Every number the pipeline, the recogniser, the event logic and the Data Processor use
lives here, checked once in `__post_init__` and passed down explicitly (no globals).

    [camera]       where frames come from and what size they must be
    [pipeline]     §5.2 contrast stretch, §5.4 median filter / threshold / array reduction
    [recognition]  §5.5b templates and the 20 % unknown limit
    [events]       §5.5 movement limits, debounce, §3.4 all-clear noise level, arm mask
    [data]         §4.5 the joint grid the BLOCKED units are computed on

The bus settings (`VisionConfig.bus`, a `protocol.runtime.BusConfig`) come from the
command line only.  `config_toml` writes a configuration back in these tables
(`workcell vision --print-config`; examples/config/vision.toml is the defaults).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cell.cspace import METHODS
from protocol.runtime import BusConfig
from protocol.tomlconfig import as_table, dump_toml, override, print_config_header

DEFAULT_TEMPLATES = Path(__file__).with_name("templates.toml")
"""The shipped templates of the dissertation's obstacles (§5.5b)."""

BUS_SOURCE = "bus"
"""`--camera bus`: Frame messages from the sim over the bus (the default)."""


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """The frame source and the frame geometry.

    Args:
        url: "bus" (sim Frame messages), "dir:PATH" (a folder of images), a device index
            ("0"), or anything cv2.VideoCapture opens (file, rtsp://, http://).
        width_px: expected frame width; frames of another size are rejected and counted.
        height_px: expected frame height.
        calibration_frames: empty-bench frames of the §5.2 calibration scan.
        reference_file: an empty-bench image to use instead of the scan (bench not empty at start).
        stall_s: no frame for this long = the camera stopped (logged, counted, waited for).
        retry_s: pause before reopening a VideoCapture source that failed.
        folder_period_s: interval between images of a folder source.
        folder_loop: replay the folder forever instead of once.
    """

    url: str = BUS_SOURCE
    width_px: int = 256
    height_px: int = 160
    calibration_frames: int = 3
    reference_file: Path | None = None
    stall_s: float = 2.0
    retry_s: float = 1.0
    folder_period_s: float = 1.0 / 30.0
    folder_loop: bool = False

    def __post_init__(self) -> None:
        if self.width_px < 8 or self.height_px < 8:
            raise ValueError(f"frame size {self.width_px}x{self.height_px} is too small (>= 8x8)")
        if self.calibration_frames < 1:
            raise ValueError("calibration_frames must be >= 1")
        for name in ("stall_s", "retry_s", "folder_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"camera.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    """Low-level vision (§5.2, §5.4).

    Args:
        median_ksize: median filter window (§5.4b: 3×3); odd.
        threshold: on the stretched reference-minus-frame difference, 0..255; 128 is half the
            back-lit contrast, so a pixel counts when at least half of it is covered.
        min_area_px: connected regions smaller than this are noise, not objects.
        black_level: Imin of the §5.2 stretch: the grey of a pixel whose back light is fully
            blocked (0 = an ideal camera; the threshold then sits a little past half cover).
        bench_window_mm: the bench level around a pixel is the grey closing of the scan over
            this window (wider than any obstacle); where the scan was darker than that (an
            obstacle or the arm was already there), the reference takes the bench level,
            so what stood there is seen.  The same gives `detect` its lone-image reference.
    """

    median_ksize: int = 3
    threshold: int = 128
    min_area_px: int = 12
    black_level: int = 0
    bench_window_mm: float = 200.0

    def __post_init__(self) -> None:
        if self.median_ksize < 1 or self.median_ksize % 2 == 0:
            raise ValueError(f"median_ksize must be odd and >= 1, got {self.median_ksize}")
        if not 0 < self.threshold < 255:
            raise ValueError(f"threshold must be in 1..254, got {self.threshold}")
        if self.min_area_px < 1:
            raise ValueError("min_area_px must be >= 1")
        if not 0 <= self.black_level < 250:
            raise ValueError(f"black_level must be in 0..249, got {self.black_level}")
        if not self.bench_window_mm > 0.0:
            raise ValueError(f"bench_window_mm must be > 0, got {self.bench_window_mm}")


@dataclass(frozen=True, slots=True)
class RecognitionConfig:
    """Template matching by average error (§5.5b).

    Args:
        templates_file: TOML of templates; `workcell vision learn` appends to it (None:
            the shipped ones, `DEFAULT_TEMPLATES`: a path of the installed package, so a
            printed configuration leaves it out and means the shipped ones wherever it runs).
        unknown_error: above this average error from every template the object is unknown.
        axis_tolerance_deg: a lying cylinder within this of the X or Y axis is modelled as a
            Cylinder along that axis, otherwise as the Box that encloses it.
    """

    templates_file: Path | None = None
    unknown_error: float = 0.20
    axis_tolerance_deg: float = 10.0

    @property
    def templates_path(self) -> Path:
        """The template file in use: `templates_file`, or the shipped one."""
        return DEFAULT_TEMPLATES if self.templates_file is None else self.templates_file

    def __post_init__(self) -> None:
        if not 0.0 < self.unknown_error < 10.0:
            raise ValueError(f"unknown_error must be in (0, 10), got {self.unknown_error}")
        if not 0.0 <= self.axis_tolerance_deg <= 45.0:
            raise ValueError("axis_tolerance_deg must be in [0, 45]")


@dataclass(frozen=True, slots=True)
class EventsConfig:
    """When a change is real (§5.5 movement limits, §3.4 all-clear) and how the arm is hidden.

    Args:
        debounce_frames: a change must persist over this many consecutive frames (2: the
            median filter already removes spot noise; each extra frame costs a frame period
            of re-plan latency).
        move_limit_mm: an object whose centre shifted more than this has moved.
        match_radius_mm: farther than this from every previous object = a new object.
        noise_factor: background noise level = noise_factor × the worst dark-pixel count of
            the empty-bench calibration scan (at least `min_noise_px`).
        min_noise_px: floor of the background noise level.
        arm_margin_mm: added to the robot model's radii when masking the arm's silhouette.
        state_stale_s: an arm configuration older than this cannot place the mask; while the
            controller says the arm is under the camera, the picture is then frozen.
    """

    debounce_frames: int = 2
    move_limit_mm: float = 5.0
    match_radius_mm: float = 60.0
    noise_factor: float = 2.0
    min_noise_px: int = 8
    arm_margin_mm: float = 10.0
    state_stale_s: float = 0.5

    def __post_init__(self) -> None:
        if self.debounce_frames < 1:
            raise ValueError("debounce_frames must be >= 1")
        if not 0.0 < self.move_limit_mm < self.match_radius_mm:
            raise ValueError("need 0 < move_limit_mm < match_radius_mm")
        if self.noise_factor < 1.0 or self.min_noise_px < 0:
            raise ValueError("noise_factor must be >= 1 and min_noise_px >= 0")
        if self.arm_margin_mm < 0.0 or not self.state_stale_s > 0.0:
            raise ValueError("arm_margin_mm must be >= 0 and state_stale_s > 0")


@dataclass(frozen=True, slots=True)
class DataConfig:
    """The Data Processor (§4.5, §5.2): obstacle models → BLOCKED units of the joint grid.

    Args:
        step_deg: the grid step (§6.4: 5°).
        method: cell.cspace.blocked_units method, one of `cell.cspace.METHODS` ("exact",
            "slices", the §4.6–4.8 sphere models).
    """

    step_deg: float = 5.0
    method: str = "exact"

    def __post_init__(self) -> None:
        if not self.step_deg > 0:
            raise ValueError(f"step_deg must be > 0, got {self.step_deg}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")


@dataclass(frozen=True, slots=True)
class VisionConfig:
    """The whole vision daemon's configuration."""

    bus: BusConfig = field(default_factory=BusConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    recognition: RecognitionConfig = field(default_factory=RecognitionConfig)
    events: EventsConfig = field(default_factory=EventsConfig)
    data: DataConfig = field(default_factory=DataConfig)


_SECTIONS = ("camera", "pipeline", "recognition", "events", "data")
"""The TOML tables: every field of `VisionConfig` but `bus` (the command line's)."""


def parse_config(data: dict[str, Any], base: Path = Path(".")) -> VisionConfig:
    """Build a VisionConfig from a TOML table; relative paths are relative to `base`.

    Raises:
        ValueError: naming the table and key on unknown or invalid entries.
    """
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ValueError(f"unknown tables {unknown}; known: {sorted(_SECTIONS)}")
    return override(VisionConfig(), data, "vision", base)


def config_toml(cfg: VisionConfig) -> str:
    """`cfg` as the TOML `parse_config` reads back to it (all but `bus`, the command line's)."""
    return dump_toml(as_table(cfg, exclude={"bus"}), print_config_header("vision"))


def load_config(path: Path | None) -> VisionConfig:
    """Read a TOML file (None = the defaults)."""
    if path is None:
        return VisionConfig()
    with open(path, "rb") as f:
        return parse_config(tomllib.load(f), base=path.parent)
