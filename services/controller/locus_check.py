"""The controller's own check of a locus: defence in depth (docs/ARCHITECTURE.md §6a).

Before a locus is followed, every move and the straight joint-space segment into it (from
where the arm is, then from move to move) is checked against

* the static environment: the bench top (`cell.collision.bench_clearance_mm`, exact, with
  the robot model's 10 mm margin), sampled every `CHECK_STEP_DEG` along each segment, as
  the planner's world model does;
* the latest BLOCKED world the controller overheard from vision on its way to the planner
  (the same START-OF-FILE / BLOCKED / END-OF-FILE transfer, `protocol.transfer`), with the
  planner's own exact unit traversal (`cell.grid.segments_clear`).

A forged or buggy locus through a BLOCKED unit or into the bench is refused whole.

*Escape.*  Vision's units are conservative (a unit is BLOCKED if the robot meets an obstacle
anywhere inside it), so an arm that is free may sit in one, and the planner then joins it to
the nearest CLEAR node by a straight piece checked on the obstacle's exact geometry, which
the controller never sees.  So when the arm's own unit is BLOCKED, the moves up to the first
one whose unit is CLEAR — at most `ESCAPE_STEPS` grid steps from the arm, the planner's
`max_ring` — are checked against the bench only; every later segment must be CLEAR.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from cell.collision import bench_clearance_mm
from cell.grid import JointGrid, segments_clear
from cell.robot import DEFAULT_MODEL, RobotModel

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

CHECK_STEP_DEG = 0.25
"""Sampling of the bench check along a segment (the planner's world model samples at 0.25°)."""
ESCAPE_STEPS = 3
"""How far (grid steps, per joint) a locus may lead out of a BLOCKED unit the arm is in."""


class LocusCheck:
    """The static environment and the last BLOCKED world heard from vision.

    Args:
        model: the robot's collision model (radii with the safety margin).
    """

    def __init__(self, model: RobotModel = DEFAULT_MODEL) -> None:
        self._model = model
        self.grid: JointGrid | None = None
        self.blocked: BoolArray | None = None
        self.world_version = 0

    def set_blocked(self, step_deg: float, blocked: BoolArray) -> None:
        """Vision's latest complete transfer: BLOCKED units on a grid of `step_deg`.

        Raises:
            ValueError: the grid does not fit the joint ranges or the array's shape.
        """
        grid = JointGrid(step_deg)
        if blocked.shape != grid.shape:
            raise ValueError(
                f"blocked units of shape {blocked.shape}, a {step_deg}° grid is {grid.shape}"
            )
        self.grid, self.blocked = grid, blocked.copy()
        self.world_version += 1
        log.info("world from vision: %d BLOCKED units (%g° grid)", int(blocked.sum()), step_deg)

    def clear_world(self) -> None:
        """Vision's empty transfer: no obstacles (all clear)."""
        self.grid = self.blocked = None
        self.world_version += 1
        log.info("world from vision: all clear")

    def refusal(self, start_deg: npt.ArrayLike, moves_deg: npt.ArrayLike) -> str | None:
        """Why the path start → moves[0] → … must not be followed, or None when it may.

        Args:
            start_deg: where the arm is. Shape (3,).
            moves_deg: the locus' configurations in order. Shape (n, 3), n ≥ 1.
        """
        start = np.asarray(start_deg, dtype=np.float64).reshape(3)
        q = np.asarray(moves_deg, dtype=np.float64).reshape(-1, 3)
        ends = np.vstack([start, q])
        a, b = ends[:-1], ends[1:]
        n = np.maximum(np.ceil(np.abs(b - a).max(axis=1) / CHECK_STEP_DEG), 1).astype(np.int64)
        seg = np.repeat(np.arange(len(a)), n + 1)
        frac = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in n])
        samples = a[seg] + frac[:, np.newaxis] * (b - a)[seg]
        gap = bench_clearance_mm(samples, self._model)
        if np.any(gap <= 0.0):
            i = int(seg[int(np.argmax(gap <= 0.0))])
            return f"segment {i} (into move {i}) reaches the bench ({float(gap.min()):.1f} mm)"
        if self.blocked is None or self.grid is None:
            return None
        first = self._escape_end(start, q)
        if first is None:
            return (
                f"the arm sits in a BLOCKED unit and the locus reaches no CLEAR one "
                f"within {ESCAPE_STEPS} grid steps"
            )
        clear = segments_clear(self.blocked, self.grid, a[first:], b[first:])
        if not np.all(clear):
            i = first + int(np.argmin(clear))
            return f"segment {i} (into move {i}) crosses a unit BLOCKED by vision"
        return None

    def free(self, q_deg: npt.ArrayLike) -> bool:
        """Whether every configuration (n, 3) is known to be free: above the bench with the
        model's skin, and in a unit vision's world leaves CLEAR (its units are conservative,
        so a configuration in a CLEAR unit keeps the skin from every obstacle it saw)."""
        q = np.asarray(q_deg, dtype=np.float64).reshape(-1, 3)
        if np.any(bench_clearance_mm(q, self._model) <= 0.0):
            return False
        if self.blocked is None or self.grid is None:
            return True
        nodes = self.grid.nearest(q)
        return not bool(np.any(self.blocked[nodes[:, 0], nodes[:, 1], nodes[:, 2]]))

    def _escape_end(self, start: FloatArray, q: FloatArray) -> int | None:
        """Index of the first segment to check against the BLOCKED units (see the module doc)."""
        assert self.grid is not None and self.blocked is not None
        blocked = self.blocked
        node = self.grid.nearest(start)[0]
        if not blocked[tuple(node)]:
            return 0
        nodes = self.grid.nearest(q)
        near = np.abs(nodes - node).max(axis=1) <= ESCAPE_STEPS
        free = ~blocked[nodes[:, 0], nodes[:, 1], nodes[:, 2]]
        for i in range(len(q)):
            if not near[i]:
                return None
            if free[i]:
                return i + 1  # segments after move i
        return None
