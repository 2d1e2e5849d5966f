"""Continuous collision truth: the physical arm against every obstacle and the bench.

The planner plans with the robot model of `cell.robot.RobotModel`, whose radii include
the 10 mm safety margin of §3.6.  The world has no margin: `PHYSICAL_MODEL` is the
arm itself (default radii minus 10 mm: upper arm 70 mm, forearm 50 mm, gripper 50 mm).
A contact here is a real collision, the ground truth end-to-end tests assert on.

Distances come from `cell.collision.clearance_mm` (never over-estimated, at most
≈0.02 mm below the exact value), one call per obstacle so each contact is named.
An exact clearance costs up to ~1 ms, too much for every 1 ms step, so each obstacle's
last computed clearance is reused while it stays positive after subtracting how far
the arm can have moved since (`motion_bound_mm`): no contact can be missed, and far
obstacles are recomputed only when the arm has come appreciably closer.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cell.collision import bench_clearance_mm, clearance_mm
from cell.obstacles import Obstacle
from cell.robot import BENCH_Z_MM, FOREARM_MM, REACH_MM, RobotModel

log = logging.getLogger(__name__)

SAFETY_MARGIN_MM = 10.0
"""§3.6: the margin the planner's model adds to the physical arm."""

PHYSICAL_MODEL = RobotModel(
    upper_arm_radius_mm=RobotModel().upper_arm_radius_mm - SAFETY_MARGIN_MM,
    forearm_radius_mm=RobotModel().forearm_radius_mm - SAFETY_MARGIN_MM,
    gripper_radius_mm=RobotModel().gripper_radius_mm - SAFETY_MARGIN_MM,
)
"""The arm without the safety margin: 70 / 50 / 50 mm."""

BENCH_NAME = "bench"


CONTACT_TOL_MM = 0.05
"""In contact, a depth is re-checked exactly once the arm may have moved it by more than this."""


def motion_bound_mm(dq_deg: np.ndarray) -> float:
    """Upper bound on how far any point of the arm's axes moves for a joint change `dq_deg`.

    Base and shoulder turn points at most the reach (380 mm) from their axes, the elbow
    at most the forearm (160 mm); the radii are fixed, so clearances change no faster.
    """
    d = np.radians(np.abs(dq_deg))
    return float(REACH_MM * (d[0] + d[1]) + FOREARM_MM * d[2])


def _translation_mm(old: Obstacle, new: Obstacle) -> float | None:
    """How far `new` is `old` moved (0 if equal); None if it changed otherwise."""
    if new == old:
        return 0.0
    centre = getattr(old, "centre_mm", None)
    if centre is None or type(new) is not type(old):
        return None
    if dataclasses.replace(new, centre_mm=centre) != old:
        return None
    return float(np.linalg.norm(np.subtract(new.centre_mm, centre)))  # type: ignore[union-attr]


@dataclass(frozen=True, slots=True)
class Contact:
    """The start of one contact episode between the arm and an obstacle.

    Args:
        t_s: simulated time of the first physics step in contact.
        q_deg: the arm's configuration then.
        obstacle: the obstacle's name ("bench" for the bench top, "obstacle-<i>" if unnamed).
        depth_mm: penetration at that step (>= 0).
    """

    t_s: float
    q_deg: tuple[float, float, float]
    obstacle: str
    depth_mm: float


class CollisionTruth:
    """Checks the physical arm at every physics step and records each contact episode.

    Args:
        obstacles: the obstacles now in the cell (replace them with `set_obstacles`).
        model: the physical arm (default `PHYSICAL_MODEL`, no safety margin).
        include_bench: also check the bench top at Z = −225 mm.

    Attributes:
        contacts: every contact episode so far, in time order.
        max_depth_mm: the deepest penetration seen per obstacle name.
    """

    def __init__(
        self,
        obstacles: Sequence[Obstacle] = (),
        model: RobotModel = PHYSICAL_MODEL,
        include_bench: bool = True,
    ) -> None:
        self.model = model
        self.include_bench = include_bench
        self.contacts: list[Contact] = []
        self.max_depth_mm: dict[str, float] = {}
        self._obstacles: tuple[Obstacle, ...] = ()
        self._names: tuple[str, ...] = ()
        self._touching: dict[str, float] = {}
        self._cache: dict[str, tuple[np.ndarray, float, bool]] = {}
        """name → (configuration, clearance there or a lower bound of it, exact or not)."""
        self.exact_evaluations = 0
        self.set_obstacles(obstacles)

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """The obstacles checked now."""
        return self._obstacles

    @property
    def touching(self) -> dict[str, float]:
        """Obstacles in contact at the last check → their penetration depth in mm."""
        return dict(self._touching)

    @property
    def depth_mm(self) -> float:
        """Deepest penetration at the last check; 0 when nothing touches."""
        return max(self._touching.values(), default=0.0)

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacle set (a scenario step); contacts with removed ones end.

        Cached clearances survive for unchanged obstacles and, less the distance moved,
        for obstacles that were only translated (a gliding obstacle updated every 10 ms).
        """
        previous = dict(zip(self._names, self._obstacles, strict=True))
        self._obstacles = tuple(obstacles)
        self._names = tuple(ob.name or f"obstacle-{i}" for i, ob in enumerate(self._obstacles))
        self._touching = {
            k: v for k, v in self._touching.items() if k in self._names or k == BENCH_NAME
        }
        cache = {BENCH_NAME: self._cache[BENCH_NAME]} if BENCH_NAME in self._cache else {}
        for name, ob in zip(self._names, self._obstacles, strict=True):
            old, cached = previous.get(name), self._cache.get(name)
            shift = _translation_mm(old, ob) if old is not None and cached is not None else None
            if cached is not None and shift is not None:
                cache[name] = (cached[0], cached[1] - shift, cached[2] and shift == 0.0)
        self._cache = cache

    def _parts(self) -> list[tuple[str, Obstacle | None]]:
        """(name, obstacle) pairs to check; None stands for the bench."""
        parts: list[tuple[str, Obstacle | None]] = list(
            zip(self._names, self._obstacles, strict=True)
        )
        if self.include_bench:
            parts.append((BENCH_NAME, None))
        return parts

    def _exact_mm(self, obstacle: Obstacle | None, q: np.ndarray) -> float:
        """One exact clearance evaluation (bench when `obstacle` is None)."""
        self.exact_evaluations += 1
        if obstacle is None:
            return float(bench_clearance_mm(q, self.model, BENCH_Z_MM)[0])
        return float(clearance_mm(q, [obstacle], self.model)[0])

    def clearances_mm(self, q_deg: Sequence[float]) -> dict[str, float]:
        """Exact clearance of the physical arm from each obstacle (and the bench), in mm."""
        q = np.asarray(q_deg, dtype=np.float64).reshape(1, 3)
        return {name: self._exact_mm(ob, q) for name, ob in self._parts()}

    def _lower_bounds_mm(self, q: np.ndarray) -> dict[str, float]:
        """Per obstacle: the cached clearance minus the motion since, or an exact one if <= 0.

        In contact (an exact clearance <= 0), the cached depth stands while the motion since
        could have changed it by at most `CONTACT_TOL_MM`: the plant holds the joints that
        pushed in, so the arm creeps, and an exact check every 1 ms step (~2 ms each) took
        the sim to half real time, and its G64 replies late (drive watchdog trips).
        """
        gaps = {}
        for name, ob in self._parts():
            cached = self._cache.get(name)
            if cached is not None:
                moved = motion_bound_mm(q[0] - cached[0])
                if cached[2] and cached[1] <= 0.0 and moved <= CONTACT_TOL_MM:
                    gaps[name] = cached[1]
                    continue
                bound = cached[1] - moved
                if bound > 0.0:
                    gaps[name] = bound
                    continue
            gap = self._exact_mm(ob, q)
            self._cache[name] = (q[0].copy(), gap, True)
            gaps[name] = gap
        return gaps

    def check(self, t_s: float, q_deg: Sequence[float]) -> list[Contact]:
        """Check one configuration; record and return the contacts that begin at this step."""
        if len(q_deg) != 3 or not all(math.isfinite(v) for v in q_deg):
            raise ValueError(f"q_deg must be three finite angles, got {q_deg!r}")
        q = (float(q_deg[0]), float(q_deg[1]), float(q_deg[2]))
        gaps = self._lower_bounds_mm(np.asarray(q).reshape(1, 3))
        now = {name: -gap for name, gap in gaps.items() if gap <= 0.0}
        onsets = [
            Contact(t_s, q, name, depth)
            for name, depth in now.items()
            if name not in self._touching
        ]
        for name, depth in now.items():
            self.max_depth_mm[name] = max(self.max_depth_mm.get(name, 0.0), depth)
        for contact in onsets:
            log.warning(
                "contact with %s at t=%.3f s, q=%s, depth %.2f mm",
                contact.obstacle,
                t_s,
                q,
                contact.depth_mm,
            )
        self.contacts.extend(onsets)
        self._touching = now
        return onsets
