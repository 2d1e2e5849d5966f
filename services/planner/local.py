"""The local heuristic Path Planner (§6.2a, §6.3, fig 6.8), for sphere obstacle models.

The second family of the dissertation, kept so that both can be compared on the same
tasks.  It works on the exact geometry (no grid): obstacles are spheres (any other model
is replaced by its enclosing sphere, the §4.6 sphere model) and the static environment is
checked on every path, as §6.7 notes it was.

Method (fig 6.8): test the direct joint-space path; where it is obstructed, find the
sub-range A…B where collisions occur, take C midway, and propose via points a distance
above and below C (in the shoulder, then the elbow, then the base), doubling the distance
until one is CLEAR (D in fig 6.8); then plan START → D and D → GOAL the same way.  Like the
original it is not complete: it may miss a path that exists (§6.7), and then says so.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from cell.collision import clearance_mm
from cell.cspace import sphere_model
from cell.obstacles import HalfSpace, Obstacle, Sphere
from cell.robot import LOWER_DEG, UPPER_DEG, RobotModel, in_limits
from services.planner.plan import PlanResult
from services.planner.search import NoPath
from services.planner.world import Infeasible

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

CHECK_STEP_DEG = 0.25
MAX_DEPTH = 6


def as_spheres(
    obstacles: Sequence[Obstacle], model: RobotModel | None = None
) -> tuple[Obstacle, ...]:
    """Spheres and the bench stay; anything else becomes its sphere model (§4.6): one
    enclosing sphere, or for an obstacle of unknown height a stack of them up to the arm's
    reach (`cell.cspace.sphere_model`: one sphere round the whole column would block all)."""
    robot = model or RobotModel()
    out: list[Obstacle] = []
    for o in obstacles:
        out += [o] if isinstance(o, (Sphere, HalfSpace)) else list(sphere_model(o, 1, robot))
    return tuple(out)


class LocalPlanner:
    """Plans with the fig 6.8 heuristic against sphere models.

    Args:
        obstacles: the obstacles (spheres, or converted to bounding spheres).
        model: the robot's collision model.
        static: the static environment (default the bench top).
    """

    def __init__(
        self,
        obstacles: Sequence[Obstacle],
        model: RobotModel | None = None,
        static: Sequence[Obstacle] = (HalfSpace(),),
    ) -> None:
        self.model = model or RobotModel()
        self.obstacles = as_spheres(obstacles, self.model) + tuple(static)
        self.checks = 0

    def _samples(self, a: FloatArray, b: FloatArray) -> FloatArray:
        n = max(2, int(np.ceil(np.abs(b - a).max() / CHECK_STEP_DEG)) + 1)
        return a + np.linspace(0.0, 1.0, n)[:, np.newaxis] * (b - a)

    def _colliding(self, q: FloatArray) -> npt.NDArray[np.bool_]:
        self.checks += len(q)
        return np.asarray((clearance_mm(q, self.obstacles, self.model) <= 0.0) | ~in_limits(q))

    def _via(self, a: FloatArray, b: FloatArray) -> FloatArray | None:
        """Fig 6.8: a CLEAR configuration D off the obstructed sub-range A…B."""
        q = self._samples(a, b)
        hit = np.flatnonzero(self._colliding(q))
        c = (q[hit[0]] + q[hit[-1]]) / 2
        span = float(np.abs(q[hit[-1]] - q[hit[0]]).max())
        dist = max(span / 2, 5.0)
        lo, hi = np.asarray(LOWER_DEG), np.asarray(UPPER_DEG)
        while dist <= 320.0:
            cands = []
            for axis in (1, 2, 0):
                for sign in (1.0, -1.0):
                    d = c.copy()
                    d[axis] += sign * dist
                    if np.all((d >= lo) & (d <= hi)):
                        cands.append(d)
            if cands:
                cands_a = np.vstack(cands)
                free = ~self._colliding(cands_a)
                if free.any():
                    return np.asarray(cands_a[np.flatnonzero(free)[0]])
            dist *= 2
        return None

    def _leg(self, a: FloatArray, b: FloatArray, depth: int) -> list[FloatArray]:
        if not self._colliding(self._samples(a, b)).any():
            return [a, b]
        if depth >= MAX_DEPTH:
            raise NoPath(
                f"local heuristic gave up after {MAX_DEPTH} levels of via points "
                "(it is not complete)"
            )
        d = self._via(a, b)
        if d is None:
            raise NoPath(
                "local heuristic found no CLEAR via point off the obstructed range "
                "(it is not complete)"
            )
        first = self._leg(a, d, depth + 1)
        return first[:-1] + self._leg(d, b, depth + 1)

    def plan(
        self,
        waypoints_deg: Sequence[npt.ArrayLike],
        names: Sequence[str] | None = None,
        from_arm: bool = False,
    ) -> PlanResult:
        """A path through the task's configurations; raises NoPath when the heuristic fails.

        Args:
            waypoints_deg: START, via points…, GOAL.
            names: labels for error messages.
            from_arm: unused (the local planner has exact geometry for everything).
        """
        pts = [np.asarray(q, dtype=np.float64).reshape(3) for q in waypoints_deg]
        if len(pts) < 2:
            raise ValueError("a task needs at least START and GOAL")
        bad = self._colliding(np.vstack(pts))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            label = names[i] if names else f"task configuration {i}"
            raise Infeasible(f"{label} {pts[i].tolist()} is in collision or out of range")
        t0 = time.perf_counter()
        path: list[FloatArray] = [pts[0]]
        task_points = [0]
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            path += self._leg(a, b, 0)[1:]
            task_points.append(len(path) - 1)
        arr = np.vstack(path)
        return PlanResult(
            arr,
            tuple(task_points),
            arr.copy(),
            {"search": 1e3 * (time.perf_counter() - t0), "smoothing": 0.0},
        )
