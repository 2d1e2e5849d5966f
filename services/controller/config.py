"""The controller's configuration: a frozen dataclass tree, read from TOML, checked on load.

    [servo]         rate, tolerances (§6.5), and one [[servo.joints]] table per joint (fig 3.17)
    [strategy]      default creep and low gain of the §7.3 tables
    [safety]        the §7.4b collision rule, the planner watchdog
    [idle]          the simulated task in the waist range (§6.5)
    [calibration]   limit-switch calibration and park (§3.6)
    [telemetry]     STATE rate

Every field has a default tuned against the sim plant, so an empty file is valid.
`config_toml` writes a configuration back in these tables (`workcell controller
--print-config`; examples/config/controller.toml is the defaults).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cell.robot import COUNTS_PER_DEG, LOWER_DEG, PARK_DEG, UPPER_DEG
from protocol.tomlconfig import as_table, dump_toml, override, print_config_header
from services.controller.luts import LawParams

SKIN_MM = 10.0
"""The safety margin the robot model's radii include over the physical arm (§3.6)."""


def _positive(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{type(obj).__name__}.{name} must be a finite number > 0, got {value!r}")


def _check_in_limits(what: str, q_deg: tuple[float, float, float]) -> None:
    for lo, v, hi in zip(LOWER_DEG, q_deg, UPPER_DEG, strict=True):
        if not lo <= v <= hi:
            raise ValueError(f"{what} configuration {q_deg} is outside the joint limits")


@dataclass(frozen=True, slots=True)
class JointConfig:
    """One joint's servo tuning.

    Args:
        max_speed_deg_s: joint speed at full drive, used for the creep speed of §7.3.
        decel_deg_s2: deceleration the switching curve assumes under full reverse.
        prop_band_counts: K of fig 3.17: proportional control only within ±K counts.
        kp: drive (fraction of full) per count of error in the proportional region.
        kd: drive per count-per-period of change of error in the proportional region.
        speed_band: speed above the switching curve, as a fraction of full speed, that
            gives full reverse (the reverse is proportional below that).
        min_drive: least drive in the proportional region outside the dead band (friction).
        ki_per_count_s: integral gain inside the proportional band (gravity, load friction).
        bias_max: clamp on the integral term (fraction of full drive).
        dac_sign: +1 if a positive DAC drive moves the joint positive (clockwise / up, §3.6).
    """

    max_speed_deg_s: float = 72.0
    decel_deg_s2: float = 600.0
    prop_band_counts: float = 40.0
    kp: float = 0.01
    kd: float = 0.05
    speed_band: float = 0.25
    min_drive: float = 0.03
    ki_per_count_s: float = 0.1
    bias_max: float = 0.3
    dac_sign: int = 1

    def __post_init__(self) -> None:
        for name in ("max_speed_deg_s", "decel_deg_s2", "prop_band_counts", "speed_band"):
            _positive(self, name)
        if self.ki_per_count_s < 0 or not 0 <= self.bias_max < 1:
            raise ValueError("ki_per_count_s must be >= 0 and bias_max in [0, 1)")
        if self.dac_sign not in (1, -1):
            raise ValueError(f"dac_sign must be +1 or -1, got {self.dac_sign}")

    def law(self, counts_per_deg: int, period_s: float, goal_tol_counts: int) -> LawParams:
        """The optimum law of this joint in counts and periods."""
        return LawParams(
            decel_cpp2=self.decel_deg_s2 * counts_per_deg * period_s**2,
            prop_band_counts=self.prop_band_counts,
            kp=self.kp,
            kd=self.kd,
            full_speed_cpp=self.max_speed_deg_s * counts_per_deg * period_s,
            speed_band=self.speed_band,
            min_drive=self.min_drive,
            dead_band_counts=goal_tol_counts / 2.0,
        )


@dataclass(frozen=True, slots=True)
class ServoConfig:
    """The joint servo level.

    Args:
        rate_hz: the fixed control rate.
        via_tol_counts: a via point is passed within this many counts (§6.5: 80).
        goal_tol_counts: the goal is reached within this many counts (§6.5: 4).
        settle_cpp: at the goal the joint must also move less than this per period.
        g64_timeout_s: deadline of one remote register-map cycle, not retried: a late reply
            costs a cycle (three in a row stop the arm) instead of leaving the last drive on
            the DACs for the transport's usual, longer timeouts.
        coordinated: keep every move on its straight joint-space segment (coordination.py);
            off: each joint runs to its target on its own, as in 1990.
        joints: base, shoulder, elbow.
    """

    rate_hz: float = 100.0
    via_tol_counts: int = 80
    goal_tol_counts: int = 4
    settle_cpp: float = 1.0
    g64_timeout_s: float = 0.05
    coordinated: bool = True
    joints: tuple[JointConfig, JointConfig, JointConfig] = (
        JointConfig(),
        JointConfig(kd=0.1),  # more damping: gravity and the spring pull the shoulder
        JointConfig(max_speed_deg_s=88.0),  # the elbow's 250:1 gearbox (sim/params.py)
    )

    def __post_init__(self) -> None:
        _positive(self, "rate_hz")
        _positive(self, "g64_timeout_s")
        if not 0 < self.goal_tol_counts <= self.via_tol_counts:
            raise ValueError("need 0 < goal_tol_counts <= via_tol_counts")
        if len(self.joints) != 3:
            raise ValueError(
                f"servo.joints needs 3 tables (base, shoulder, elbow), got {len(self.joints)}"
            )

    @property
    def period_s(self) -> float:
        """The control period."""
        return 1.0 / self.rate_hz

    def joint_values(self, name: str) -> tuple[float, float, float]:
        """One JointConfig field for the three joints."""
        b, s, e = (float(getattr(j, name)) for j in self.joints)
        return (b, s, e)

    def full_speed_cpp(self) -> tuple[float, float, float]:
        """Per joint, the speed at full drive in counts per period."""
        b, s, e = (
            j.max_speed_deg_s * c * self.period_s
            for j, c in zip(self.joints, COUNTS_PER_DEG, strict=True)
        )
        return (b, s, e)

    def laws(self) -> tuple[LawParams, LawParams, LawParams]:
        """The optimum law of each joint."""
        b, s, e = (
            j.law(cpd, self.period_s, self.goal_tol_counts)
            for j, cpd in zip(self.joints, COUNTS_PER_DEG, strict=True)
        )
        return (b, s, e)


@dataclass(frozen=True, slots=True)
class StrategyConfig:
    """Defaults of the §7.3 tables when a LUT-CHANGE or a locus flag leaves them unset.

    Args:
        creep: irrelevant stop: preset drive at zero error (fraction of full).
        low_gain: irregular stop: gain of the low-gain table.
        pass_creep: the creep through a pass-through point: a non-vital move flagged
            IRRELEVANT without CHANGE_LUT (the planner's intermediate configurations),
            for each joint that goes on in the same direction.
    """

    creep: float = 0.25
    low_gain: float = 0.35
    pass_creep: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.creep < 1 or not 0 < self.low_gain <= 1 or not 0 < self.pass_creep < 1:
            raise ValueError(
                "strategy.creep and pass_creep must be in (0, 1), strategy.low_gain in (0, 1]"
            )


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Collision stop (§7.4b) and planner watchdog.

    Args:
        reading_period_s: velocity readings for the collision rule are this far apart.
        low_speed_deg_s: a reading is "low velocity" below this speed.
        large_error_counts: and "large error" above this error.
        readings: consecutive low-velocity, large-error readings that mean a collision (§7.4: 3).
        watch_planner: finish the current move and hold when the planner's liveliness goes.
        park_on_shutdown_s: on SIGINT/SIGTERM, park first (at most this long), then zero the
            DACs; 0 = zero the DACs at once.
        encoder_margin_deg: a reading this far outside a joint's limits is a fault, not a
            position (the end stops sit 2° beyond them).
        following_margin_mm: how much of the robot model's 10 mm safety skin the arm may use
            off its commanded straight segment before the following-error guard stops it
            (`safety.displacement_bound_mm` of the deviation in degrees; in any pose at
            least 1.02° for 10 mm, `safety.skin_deg`).
        stray_cap_mm: off its segment by more than `following_margin_mm` but no more than
            this, with the arm (now and 50 ms ahead) in space the controller knows is free
            (above the bench, in units vision's world leaves CLEAR), the arm is not held: it
            strays where any path could go, and the servo brings it back (counted as
            `strays`).  Beyond it, or heading for the bench or a BLOCKED unit, it is held.
        area_min_interval_s: ROBOT-ENTERING / ROBOT-LEAVING never closer together than this.
    """

    reading_period_s: float = 0.05
    low_speed_deg_s: float = 2.0
    large_error_counts: int = 400
    readings: int = 3
    watch_planner: bool = True
    park_on_shutdown_s: float = 6.0
    encoder_margin_deg: float = 5.0
    following_margin_mm: float = SKIN_MM
    stray_cap_mm: float = 3 * SKIN_MM
    area_min_interval_s: float = 0.2

    def __post_init__(self) -> None:
        for name in (
            "reading_period_s",
            "low_speed_deg_s",
            "encoder_margin_deg",
            "following_margin_mm",
            "stray_cap_mm",
            "area_min_interval_s",
        ):
            _positive(self, name)
        if self.stray_cap_mm < self.following_margin_mm:
            raise ValueError("safety.stray_cap_mm cannot be less than safety.following_margin_mm")
        if self.following_margin_mm > SKIN_MM:
            raise ValueError(f"safety.following_margin_mm cannot exceed the {SKIN_MM} mm skin")
        if self.readings < 1 or self.large_error_counts < 1:
            raise ValueError("safety.readings and safety.large_error_counts must be >= 1")
        if self.park_on_shutdown_s < 0:
            raise ValueError("safety.park_on_shutdown_s must be >= 0")


@dataclass(frozen=True, slots=True)
class IdleConfig:
    """The simulated task while no path is pending (§6.5): the waist swings between two angles.

    Args:
        enabled: run the task (off: hold where the last path ended).
        waist_deg: the two base angles of the swing.
        pose_deg: shoulder and elbow during the task.
    """

    enabled: bool = True
    waist_deg: tuple[float, float] = (-30.0, 30.0)
    pose_deg: tuple[float, float] = (PARK_DEG[1], PARK_DEG[2])

    def __post_init__(self) -> None:
        q = (self.waist_deg[0], *self.pose_deg), (self.waist_deg[1], *self.pose_deg)
        for config in q:
            _check_in_limits("idle", config)


@dataclass(frozen=True, slots=True)
class RecoveryConfig:
    """After a real collision stop (§9.6): back off along the path just followed, restore the
    look-up table selection, and hold for the planner's new locus.

    Args:
        enabled: back off at all (off: stay stopped at zero drive until a new locus).
        pause_s: zero drive this long first, so the arm stops pushing and comes to rest.
        back_off_deg: go back along the trail to the first point at least this far (largest
            joint difference) from where the arm stopped, or to the trail's start.
        speed: the drive cap while backing off (fraction of full).
        timeout_s: not back within this: stopped (zero drive) until a new locus — the way
            back is blocked too, and a small error pushing against it would never trip §7.4b.
        max_per_task: collision stops of one task that are recovered from; after that the
            arm stays stopped until a new locus.  1: one more try, so a cause that is gone (a
            moving obstacle, a §7.3 change, a false detection) costs one back off, and an
            obstacle nobody sees is met at most twice.
    """

    enabled: bool = True
    pause_s: float = 0.2
    back_off_deg: float = 3.0
    speed: float = 0.3
    timeout_s: float = 3.0
    max_per_task: int = 1

    def __post_init__(self) -> None:
        for name in ("pause_s", "back_off_deg", "speed", "timeout_s"):
            _positive(self, name)
        if self.speed > 1.0:
            raise ValueError("recovery.speed must be at most 1 (full drive)")
        if self.max_per_task < 0:
            raise ValueError("recovery.max_per_task must be >= 0")


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    """Limit-switch calibration and park (§3.6).

    Each joint in turn is servoed along a slowly moving target towards its switch:
    fast until the switch makes, back off, then very slowly to catch the switch's
    edge to within a count or two; the others hold still.

    Args:
        enabled: calibrate at start (off: the counters' power-up value is taken as zero).
        order: joints in the safe order: shoulder, then elbow, then base (§3.6).
        direction: per joint (base, shoulder, elbow), the sign of the motion towards its switch
            (the sim's switches sit at the upper ends: shoulder up, elbow raised, base clockwise).
        switch_deg: per joint, the angle at which its limit switch makes.
        speed_deg_s: the search speed.
        slow_speed_deg_s: the speed of the final approach to the switch's edge.
        backoff_deg: how far to back off before the final approach.
        travel_deg: give up (fault) if a switch has not made within this much travel.
        park: park at `cell.robot.PARK_DEG` afterwards.
    """

    enabled: bool = True
    order: tuple[int, int, int] = (1, 2, 0)
    direction: tuple[int, int, int] = (1, 1, 1)
    switch_deg: tuple[float, float, float] = UPPER_DEG
    speed_deg_s: float = 20.0
    slow_speed_deg_s: float = 1.0
    backoff_deg: float = 1.0
    travel_deg: float = 320.0
    park: bool = True

    def __post_init__(self) -> None:
        if sorted(self.order) != [0, 1, 2]:
            raise ValueError(
                f"calibration.order must be a permutation of 0, 1, 2, got {self.order}"
            )
        if any(d not in (1, -1) for d in self.direction):
            raise ValueError("calibration.direction entries must be +1 or -1")
        for name in ("speed_deg_s", "slow_speed_deg_s", "backoff_deg", "travel_deg"):
            _positive(self, name)


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """STATE telemetry.

    Args:
        state_rate_hz: STATE messages per second (≈10–20).
        outbox_size: bound of the outgoing message queue.
    """

    state_rate_hz: float = 15.0
    outbox_size: int = 256

    def __post_init__(self) -> None:
        _positive(self, "state_rate_hz")
        if self.outbox_size < 8:
            raise ValueError("telemetry.outbox_size must be >= 8")


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """The whole controller configuration."""

    servo: ServoConfig = field(default_factory=ServoConfig)
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    idle: IdleConfig = field(default_factory=IdleConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)

    def __post_init__(self) -> None:
        if self.safety.reading_period_s < self.servo.period_s:
            raise ValueError("safety.reading_period_s must be at least one servo period")


def parse_config(data: dict[str, Any]) -> ControllerConfig:
    """Build the configuration from a parsed TOML document; ValueError names the bad field."""
    return override(ControllerConfig(), data, "controller")


def config_toml(cfg: ControllerConfig) -> str:
    """`cfg` as the TOML `parse_config` reads back to it."""
    return dump_toml(as_table(cfg), print_config_header("controller"))


def load_config(path: Path | None) -> ControllerConfig:
    """Read the configuration from a TOML file (None: the defaults)."""
    if path is None:
        return ControllerConfig()
    with path.open("rb") as f:
        return parse_config(tomllib.load(f))
