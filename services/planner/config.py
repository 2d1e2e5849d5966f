"""The planner's configuration: frozen dataclasses, read from TOML, checked on load.

    [planner]    grid step, static environment, planner family and metric, §6.5 spacing,
                 approach speed, timeouts, collision policy
    [robot]      the collision model's radii (margin included, §3.6)
    [timing]     the time model (services.planner.timing)
    [peaks]      the Peak Detector's thresholds (§7.3–7.4)
    [adaption]   how far each repetition changes the look-up tables (§7.3)

Every field has a default, so an empty file (or none) is valid.  Unknown sections or keys
are errors naming the table and key, so a typo never passes silently.  `config_toml`
writes a configuration back in these tables (`workcell planner --print-config`;
examples/config/planner.toml is the defaults).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cell.robot import PARK_DEG, RobotModel, in_limits
from protocol.runtime import BusConfig
from protocol.tomlconfig import as_table, dump_toml, override, print_config_header
from services.planner.adapter import CurrentAdaptionConfig
from services.planner.peaks import PeakConfig
from services.planner.search import Metric
from services.planner.timing import TimingConfig

PLANNERS = ("global", "local")


@dataclass(frozen=True)
class PlannerConfig:
    """Everything the planner daemon and `workcell plan` need.

    Args:
        step_deg: joint grid spacing (§6.4: 5°).
        static_file: polyhedra of the static environment (None: the bench top alone, §6.6).
        cache_dir: where the static environment's BLOCKED units are cached.
        planner: "global" (grid search, §6.4) or "local" (heuristic, §6.3).
        metric: "l1" (total joint movement) or "time" (largest joint move / joint speed).
        intermediate_step_deg: §6.5 spacing of the configurations sent to the controller.
        approach_speed: speed scale of the last approach / first retreat move (§6.2: 1/3).
        adapt_rules: apply the §8.6 rules to every planned path.
        stop_on_unexpected_transient: also STOP on a transient that neither a NEW-DEMAND nor
            a change of the drive explains (§7.4c; needs the DACs with the motor currents,
            services/planner/peaks.py): a change of load with a steady drive, the arm meeting
            something.  Off by default: 0 of 170 such transients stayed unexplained in 40 s
            contact-free on the plant in lock-step, but the 100-run fault campaign had 24
            stops from it with no contact (mostly the shoulder near rest; a joint that
            sticks looks like one that meets something), against 0 collisions without it.
        go_home: after a task's last repetition, plan the way back to `home_deg` and send
            it as one more locus (the controller's idle task starts there, §6.5); off: the
            controller finds its own way back, retracing what it followed.
        home_deg: where the arm goes after a task (default: park, inside the idle range).
        reply_timeout_s: deadline of every bus wait (task CLI, sends).
        world_wait_s: after ENVIRONMENT-CHANGED, how long a re-plan waits for vision's new
            world model before it plans in the last one.
        world_request_s: while there is no world model from vision, how often the planner
            asks vision for it (WORLD-REQUEST); tasks are refused until it comes.
        recovery_timeout_s: after a collision (§9.6), how long the active task waits for
            the controller to back off and hold; then the task fails (the controller stays
            stopped when it cannot back off or the task collided too often).
        robot: the collision model.
        timing: the time model.
        peaks: Peak Detector thresholds.
        adaption: §7.3 LUT adaption steps.
        bus: the bus settings (from the command line, `protocol.runtime.bus_config_from_args`).
    """

    step_deg: float = 5.0
    static_file: Path | None = None
    cache_dir: Path | None = None
    planner: str = "global"
    metric: Metric = Metric.L1
    intermediate_step_deg: float = 5.0
    approach_speed: float = 1.0 / 3.0
    adapt_rules: bool = True
    stop_on_unexpected_transient: bool = False
    go_home: bool = True
    home_deg: tuple[float, float, float] = PARK_DEG
    reply_timeout_s: float = 5.0
    world_wait_s: float = 2.0
    world_request_s: float = 1.0
    recovery_timeout_s: float = 5.0
    robot: RobotModel = field(default_factory=RobotModel)
    timing: TimingConfig = field(default_factory=TimingConfig)
    peaks: PeakConfig = field(default_factory=PeakConfig)
    adaption: CurrentAdaptionConfig = field(default_factory=CurrentAdaptionConfig)
    bus: BusConfig = field(default_factory=BusConfig)

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"planner.planner must be one of {PLANNERS}, got {self.planner!r}")
        for name in (
            "step_deg",
            "intermediate_step_deg",
            "reply_timeout_s",
            "world_wait_s",
            "world_request_s",
            "recovery_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"planner.{name} must be > 0, got {getattr(self, name)!r}")
        if len(self.home_deg) != 3 or not bool(in_limits(self.home_deg)[0]):
            raise ValueError(
                f"planner.home_deg must be 3 angles in the joint limits, got {self.home_deg!r}"
            )
        if not 0 < self.approach_speed <= 1:
            raise ValueError(
                f"planner.approach_speed must be in (0, 1], got {self.approach_speed!r}"
            )


_SECTIONS = ("robot", "timing", "peaks", "adaption")
"""The tables beside `[planner]`: fields of `PlannerConfig` that are dataclasses."""


def parse_config(data: dict[str, Any]) -> PlannerConfig:
    """A config from a parsed TOML document; ValueError names the table and key on bad input.

    The document has a `[planner]` table and the `[robot]`, `[timing]`, `[peaks]` and
    `[adaption]` tables (each a field of `PlannerConfig`).
    """
    unknown = sorted(set(data) - {"planner", *_SECTIONS})
    if unknown:
        raise ValueError(
            f"unknown table(s) {', '.join(unknown)}; known: planner, {', '.join(_SECTIONS)}"
        )
    top = data.get("planner", {})
    if not isinstance(top, dict):
        raise ValueError("[planner] must be a table")
    clash = sorted(set(top) & set(_SECTIONS))
    if clash:
        raise ValueError(f"[planner] {', '.join(clash)}: give these as tables of their own")
    table = {**top, **{name: data[name] for name in _SECTIONS if name in data}}
    return override(PlannerConfig(), table, "planner")


def config_toml(cfg: PlannerConfig) -> str:
    """`cfg` as the TOML `parse_config` reads back to it (all but `bus`, the command line's)."""
    table = as_table(cfg, exclude={"bus"})
    top = {key: value for key, value in table.items() if key not in _SECTIONS}
    document = {"planner": top, **{name: table[name] for name in _SECTIONS}}
    return dump_toml(document, print_config_header("planner"))


def load_config(path: str | Path | None) -> PlannerConfig:
    """Read a TOML file (None: all defaults)."""
    if path is None:
        return PlannerConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"cannot read planner config {p}: {err}") from err
    return parse_config(data)
