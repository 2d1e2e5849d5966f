"""The planner's world model: what is BLOCKED, and which configurations a task may use (§6.1 i).

A `WorldModel` is an immutable snapshot: the cached static environment (the bench top and
optional polyhedra, §6.6) plus the dynamic obstacles of the last *complete* transfer from
vision.  A new transfer builds a new snapshot and the daemon swaps one reference, so a
plan always sees one consistent world (never half an old and half a new transfer).

Two kinds of knowledge live side by side:

* `exact`: obstacles whose geometry is known (the bench, static polyhedra, the obstacles of
  an offline scene).  Configurations are checked against them with `cell.collision`.
* `unknown`: units BLOCKED by vision, whose geometry the planner never sees (§3.4: vision
  sends BLOCKED nodes only).  A configuration in such a unit cannot be proved free, so it
  is refused.

Feasibility of a given configuration is decided on the exact geometry, not on its unit:
a valid configuration whose unit is BLOCKED (the unit test is conservative) is *anchored*
to the nearest CLEAR node by a straight segment that is itself checked.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from cell.collision import clearance_mm
from cell.grid import JointGrid, segments_clear
from cell.obstacles import HalfSpace, Obstacle
from cell.robot import LOWER_DEG, UPPER_DEG, RobotModel, as_configurations, in_limits

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

CHECK_STEP_DEG = 0.25
"""Sampling of exact segment checks (the same resolution the tests verify paths at)."""


class Infeasible(Exception):
    """A task configuration that cannot be used; `reason` says why (§6.1 i)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


@dataclass(frozen=True, slots=True)
class Anchor:
    """Where a configuration joins the grid.

    Args:
        q_deg: the configuration.
        node_idx: the CLEAR node it joins (3,).
        joined: True when its own unit is BLOCKED and a checked segment joins it to `node_idx`.
    """

    q_deg: FloatArray
    node_idx: IntArray
    joined: bool


@dataclass(frozen=True, kw_only=True)
class WorldModel:
    """One consistent snapshot of the cell.

    Args:
        grid: the joint grid.
        static_blocked: BLOCKED units of the static environment (cached, §6.6).
        dynamic_blocked: BLOCKED units of the dynamic obstacles (vision, or a scene's obstacles).
        static_exact: static obstacles of known geometry (the bench, polyhedra).
        dynamic_exact: dynamic obstacles of known geometry (an offline scene's).
        unknown: the part of `dynamic_blocked` whose geometry is not known (vision's units).
        model: the robot's collision model.
        version: counts world updates (the transfer id that produced it, 0 = static only).
    """

    grid: JointGrid
    static_blocked: BoolArray
    dynamic_blocked: BoolArray
    static_exact: tuple[Obstacle, ...] = (HalfSpace(),)
    dynamic_exact: tuple[Obstacle, ...] = ()
    unknown: BoolArray | None = None
    model: RobotModel = field(default_factory=RobotModel)
    version: int = 0
    blocked: BoolArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("static_blocked", "dynamic_blocked"):
            shape = np.shape(getattr(self, name))
            if shape != self.grid.shape:
                raise ValueError(f"{name} has shape {shape}, grid is {self.grid.shape}")
        if self.unknown is not None and np.shape(self.unknown) != self.grid.shape:
            raise ValueError(
                f"unknown has shape {np.shape(self.unknown)}, grid is {self.grid.shape}"
            )
        blocked = np.asarray(self.static_blocked, dtype=np.bool_) | np.asarray(
            self.dynamic_blocked, dtype=np.bool_
        )
        blocked.setflags(write=False)
        object.__setattr__(self, "blocked", blocked)

    @classmethod
    def static_only(
        cls,
        grid: JointGrid,
        static_blocked: BoolArray,
        exact: Sequence[Obstacle] = (HalfSpace(),),
        model: RobotModel | None = None,
    ) -> WorldModel:
        """The world before any transfer from vision: the static environment alone."""
        return cls(
            grid=grid,
            static_blocked=static_blocked,
            dynamic_blocked=grid.empty(),
            static_exact=tuple(exact),
            model=model or RobotModel(),
        )

    def with_vision(self, dynamic_blocked: BoolArray, version: int) -> WorldModel:
        """A new snapshot with vision's BLOCKED units in place of the previous dynamic part."""
        d = np.asarray(dynamic_blocked, dtype=np.bool_)
        return replace(self, dynamic_blocked=d, dynamic_exact=(), unknown=d, version=version)

    def with_obstacles(
        self, obstacles: Sequence[Obstacle], dynamic_blocked: BoolArray, version: int = 0
    ) -> WorldModel:
        """A new snapshot whose dynamic obstacles are known exactly (offline scenes, tests)."""
        d = np.asarray(dynamic_blocked, dtype=np.bool_)
        return replace(
            self, dynamic_blocked=d, dynamic_exact=tuple(obstacles), unknown=None, version=version
        )

    @property
    def exact(self) -> tuple[Obstacle, ...]:
        """Every obstacle of known geometry."""
        return self.static_exact + self.dynamic_exact

    def clearance_mm(self, q_deg: npt.ArrayLike) -> FloatArray:
        """Smallest gap to any obstacle of known geometry, mm (n,)."""
        return clearance_mm(as_configurations(q_deg), self.exact, self.model)

    def _in_unknown(self, q_deg: FloatArray) -> BoolArray:
        if self.unknown is None:
            return np.zeros(len(q_deg), dtype=np.bool_)
        idx = self.grid.nearest(q_deg)
        return np.asarray(self.unknown[idx[:, 0], idx[:, 1], idx[:, 2]])

    def segment_free(
        self, a_deg: npt.ArrayLike, b_deg: npt.ArrayLike, escape: bool = False
    ) -> bool:
        """Whether the straight segment a → b is free on the exact geometry (sampled at 0.25°)
        and crosses no unit that vision BLOCKED (`escape`: except those, see `anchor`)."""
        a = as_configurations(a_deg)[0]
        b = as_configurations(b_deg)[0]
        n = max(2, int(np.ceil(np.abs(b - a).max() / CHECK_STEP_DEG)) + 1)
        q = a + np.linspace(0.0, 1.0, n)[:, np.newaxis] * (b - a)
        if not np.all(in_limits(q)) or np.any(self.clearance_mm(q) <= 0.0):
            return False
        if (
            not escape
            and self.unknown is not None
            and not segments_clear(self.unknown, self.grid, a, b)[0]
        ):
            return False
        return True

    def check(self, q_deg: npt.ArrayLike, what: str) -> FloatArray:
        """Refuse a configuration that is out of range or in collision (§6.1 i).

        Raises:
            Infeasible: with the reason, naming `what` (e.g. "GOAL", "via point 2").
        """
        return np.asarray(self.check_all([q_deg], [what])[0])

    def check_all(
        self, qs_deg: Sequence[npt.ArrayLike], names: Sequence[str], escape: Sequence[bool] = ()
    ) -> FloatArray:
        """`check` for several configurations with one exact-geometry query (~10 ms a call).

        Args:
            escape: per configuration, True for where the arm *is* (see `anchor`): a unit
                vision BLOCKED does not refuse it.

        Returns:
            The configurations (n, 3).
        """
        rows = []
        for q_deg, what in zip(qs_deg, names, strict=True):
            q = np.asarray(q_deg, dtype=np.float64)
            if q.shape != (3,) or not np.all(np.isfinite(q)):
                raise Infeasible(
                    f"{what} {np.asarray(q_deg).tolist()} is not one finite configuration"
                )
            if not in_limits(q)[0]:
                raise Infeasible(
                    f"{what} {tuple(q.tolist())} is outside the joint limits "
                    f"{list(zip(LOWER_DEG, UPPER_DEG, strict=True))}"
                )
            rows.append(q)
        q_all = np.vstack(rows)
        gaps = self.clearance_mm(q_all)
        for q, what, gap in zip(q_all, names, gaps, strict=True):
            if gap <= 0.0:
                near = min(self.exact, key=lambda o: float(clearance_mm(q, [o], self.model)[0]))
                label = near.name or type(near).__name__
                raise Infeasible(f"{what} {tuple(q.tolist())} collides with {label} ({gap:.1f} mm)")
        unknown = self._in_unknown(q_all)
        lenient = list(escape) + [False] * (len(q_all) - len(escape))
        for q, what, bad, ok in zip(q_all, names, unknown, lenient, strict=True):
            if bad and not ok:
                raise Infeasible(
                    f"{what} {tuple(q.tolist())} lies in a unit BLOCKED by vision "
                    "(obstacle geometry unknown)"
                )
        return q_all

    def anchor(
        self,
        q_deg: npt.ArrayLike,
        what: str,
        max_ring: int = 3,
        checked: bool = False,
        escape: bool = False,
    ) -> Anchor:
        """Check a configuration and join it to the grid.

        Its nearest node when that unit is CLEAR (the straight piece lies inside the unit);
        otherwise the nearest CLEAR node within `max_ring` steps whose straight segment from
        the configuration is free on the exact geometry.

        Args:
            checked: the configuration already passed `check` / `check_all`.
            escape: the configuration is where the arm is.  Vision's units are conservative
                (a unit is BLOCKED if the robot meets an obstacle anywhere in it), so an arm
                that is free on the exact static geometry may sit in one; it must be able to
                leave, so its join segment is checked on the exact geometry only.

        Raises:
            Infeasible: the configuration is refused, or no CLEAR node can be joined.
        """
        q = np.asarray(q_deg, dtype=np.float64) if checked else self.check(q_deg, what)
        node = self.grid.nearest(q)[0]
        if not self.blocked[tuple(node)]:
            return Anchor(q, node, joined=False)
        r = np.arange(-max_ring, max_ring + 1)
        ring = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        cand = node + ring
        cand = cand[np.all((cand >= 0) & (cand < np.asarray(self.grid.shape)), axis=1)]
        cand = cand[~self.blocked[cand[:, 0], cand[:, 1], cand[:, 2]]]
        order = np.argsort(np.abs(self.grid.angles(cand) - q).sum(axis=1), kind="stable")
        for c in cand[order]:
            if self.segment_free(q, self.grid.angles(c)[0], escape=escape):
                log.debug("%s %s joined to CLEAR node %s", what, q, c)
                return Anchor(q, c, joined=True)
        raise Infeasible(
            f"{what} {tuple(q.tolist())} is free but no CLEAR node within {max_ring} steps "
            "can be reached from it in a straight line"
        )
