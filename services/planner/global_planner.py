"""The global Path Planner's pipeline (§6.4): anchor → grid search → post-processing, per leg.

For each leg of a task (START → via → … → GOAL) the direct straight segment is tried
first (§6.1: "when no obstacles were detected … the direct trajectory locus from START to
GOAL was selected"); only when the grid says it is blocked does the search run.  The node
path then goes through the §6.4 post-processing (`services.planner.smoothing`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from cell.grid import segments_clear
from services.planner.plan import PlanResult
from services.planner.search import CostModel, GridSearch
from services.planner.smoothing import (
    merge_diagonals,
    remove_constant_steps,
    shortcut,
)
from services.planner.world import Anchor, WorldModel

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class GlobalPlanner:
    """Plans on one world model; build a new one when the world changes.

    Args:
        world: the snapshot to plan in.
        cost: the search metric.
        smooth: run the §6.4 post-processing (off: the raw node path, for comparisons).
        clock: the clock of `timings_ms` (wall time; the benchmark passes `time.thread_time`
            to measure CPU time on a shared machine).
    """

    def __init__(
        self,
        world: WorldModel,
        cost: CostModel | None = None,
        smooth: bool = True,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.clock = clock
        self.world = world
        self.cost = cost or CostModel()
        self.smooth = smooth
        self._search = GridSearch(world.blocked, world.grid.step_deg, self.cost)

    def plan(
        self,
        waypoints_deg: Sequence[npt.ArrayLike],
        names: Sequence[str] | None = None,
        from_arm: bool = False,
    ) -> PlanResult:
        """A path through the task's configurations in order.

        Args:
            waypoints_deg: START, via points…, GOAL (at least two).
            names: labels for error messages (default START, via point i, GOAL).
            from_arm: the first configuration is where the arm is (`WorldModel.anchor` escape).

        Raises:
            Infeasible: a configuration is refused (§6.1 i).
            NoPath: a leg has no CLEAR path on the grid.
        """
        if len(waypoints_deg) < 2:
            raise ValueError("a task needs at least START and GOAL")
        labels = list(names) if names else _labels(len(waypoints_deg))
        t0 = self.clock()
        escape = [from_arm] + [False] * (len(waypoints_deg) - 1)
        qs = self.world.check_all(waypoints_deg, labels, escape)
        anchors = [
            self.world.anchor(q, label, checked=True, escape=e)
            for q, label, e in zip(qs, labels, escape, strict=True)
        ]
        timings = {"feasibility": 1e3 * (self.clock() - t0), "search": 0.0, "smoothing": 0.0}
        pieces: list[FloatArray] = []
        raws: list[FloatArray] = []
        expanded = 0
        task_points = [0]
        for a, b in zip(anchors[:-1], anchors[1:], strict=True):
            raw, path, n = self._leg(a, b, timings)
            expanded += n
            raws.append(raw if not raws else raw[1:])
            pieces.append(path if not pieces else path[1:])
            task_points.append(task_points[-1] + len(path) - 1)
        return PlanResult(
            path_deg=np.vstack(pieces),
            task_points=tuple(task_points),
            raw_deg=np.vstack(raws),
            timings_ms=timings,
            expanded=expanded,
        )

    def _leg(
        self, a: Anchor, b: Anchor, timings: dict[str, float]
    ) -> tuple[FloatArray, FloatArray, int]:
        grid, blocked = self.world.grid, self.world.blocked
        t0 = self.clock()
        direct = np.vstack([a.q_deg, b.q_deg])
        if segments_clear(blocked, grid, a.q_deg, b.q_deg)[0]:
            timings["search"] += 1e3 * (self.clock() - t0)
            return direct, direct, 0
        result = self._search.search(a.node_idx, b.node_idx)
        t1 = self.clock()
        timings["search"] += 1e3 * (t1 - t0)
        nodes_deg = grid.angles(result.path_idx)
        raw = np.vstack([a.q_deg, nodes_deg, b.q_deg])
        if not self.smooth:
            return raw, _dedupe(raw), result.expanded
        core = grid.angles(merge_diagonals(result.path_idx))
        core = remove_constant_steps(core)
        # A configuration inside a CLEAR unit is part of the pull; a joined one keeps its
        # checked segment to its node (the grid cannot vouch for a BLOCKED unit).
        head = [] if a.joined else [a.q_deg]
        tail = [] if b.joined else [b.q_deg]
        pulled = shortcut(np.vstack([*head, core, *tail]), blocked, grid, self.cost.norm)
        path = np.vstack(
            [*([a.q_deg] if a.joined else []), pulled, *([b.q_deg] if b.joined else [])]
        )
        timings["smoothing"] += 1e3 * (self.clock() - t1)
        return raw, _dedupe(path), result.expanded


def _labels(n: int) -> list[str]:
    return ["START", *[f"via point {i}" for i in range(1, n - 1)], "GOAL"]


def _dedupe(path: FloatArray) -> FloatArray:
    """Drop repeated consecutive configurations (a START exactly on its node, for instance)."""
    keep = np.concatenate([[True], np.any(np.abs(np.diff(path, axis=0)) > 1e-9, axis=1)])
    keep[-1] = True
    out = path[keep]
    if len(out) >= 2 and np.all(np.abs(out[-1] - out[-2]) <= 1e-9):
        out = np.delete(out, -2, axis=0)
    return np.asarray(out)
