"""Tasks (§6.1–6.2): feasibility → path planning → adaption → trajectory locus.

A task is a sequence of moves (START, via points, GOAL) with a vital flag per move.  Each
configuration is checked first (§6.1 i: out of range or in collision is refused); then the
chosen planner finds the path; the Path Adapter's §8.6 rules may add via points; finally
the locus gets the §6.5 intermediate configurations and the move flag bytes.

Approach planning (§6.2 a): with ``approach_mm > 0`` the arm goes to the configuration
with the fore-tip that far above the GOAL's, then straight down (fore-tip on a vertical
line, 1 mm apart) at `approach_speed` of normal speed, and lifts back the same way
afterwards (the §6.2 retreat).  Those short moves near a surface are checked on the exact
geometry, not on the grid.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.robot import LOWER_DEG, UPPER_DEG, elbow_and_foretip, inverse_kinematics_deg
from protocol.messages import MoveFlags, Q, Task
from protocol.transfer import Locus, LocusMove
from services.planner.adapter import Adaption, apply_rules
from services.planner.config import PlannerConfig
from services.planner.global_planner import GlobalPlanner
from services.planner.local import LocalPlanner
from services.planner.plan import PlanResult
from services.planner.search import CostModel
from services.planner.smoothing import intermediate
from services.planner.timing import motion_time_s
from services.planner.world import Infeasible, WorldModel

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

APPROACH_STEP_MM = 1.0


@dataclass(frozen=True)
class TaskPlan:
    """A planned task, ready to become a locus.

    Args:
        task_id: the TASK's id.
        path_deg: the via points (n, 3), from where the arm is to the last move's end.
        task_points: index into `path_deg` of the first point and of each task point after it
            (via points, then GOAL).
        flags: the flag byte of each move (n − 1): the move that ends at path_deg[i + 1].
        speeds: speed scale of each move.
        motion_time_s: time of the path under the time model.
        plan: the planner's result (before adaption and approach).
        adaption: the §8.6 rules' result (None when off).
        plan_ms: planning time, feasibility to adaption.
        lead: task points before the task's own moves (1 when the locus first takes the arm
            from where it is to an explicit START, else 0).
    """

    task_id: int
    path_deg: FloatArray
    task_points: tuple[int, ...]
    flags: tuple[MoveFlags, ...]
    speeds: tuple[float, ...]
    motion_time_s: float
    plan: PlanResult
    adaption: Adaption | None
    plan_ms: float
    lead: int = 0

    def locus(self, path_id: int, max_step_deg: float) -> tuple[Locus, tuple[int, ...]]:
        """The trajectory locus with the §6.5 intermediate configurations, and the locus move
        number that ends at each task point after the first.

        Intermediate configurations are non-vital irrelevant moves (the joints go on in the
        same direction); each via point keeps its own flag byte and speed.
        """
        pts, via = intermediate(self.path_deg, max_step_deg)
        moves: list[LocusMove] = []
        for k in range(len(self.flags)):
            for i in range(int(via[k]) + 1, int(via[k + 1]) + 1):
                q = tuple(float(v) for v in pts[i])
                last = i == via[k + 1]
                flag = self.flags[k] if last else MoveFlags.IRRELEVANT
                moves.append(LocusMove((q[0], q[1], q[2]), flag, self.speeds[k]))
        ends = tuple(int(via[i]) - 1 for i in self.task_points[1:])
        return Locus(path_id=path_id, moves=tuple(moves), task_id=self.task_id), ends


class TaskPlanner:
    """Plans tasks in one world model with one configuration."""

    def __init__(self, cfg: PlannerConfig, world: WorldModel) -> None:
        self.cfg = cfg
        self.world = world
        self.cost = CostModel(cfg.metric, cfg.timing.speed_deg_s)
        self._global: GlobalPlanner | None = None

    def _planner(self) -> GlobalPlanner | LocalPlanner:
        if self.cfg.planner == "local":
            if self.world.unknown is not None and self.world.unknown.any():
                raise Infeasible(
                    "the local planner needs obstacle geometry; vision sent BLOCKED units only"
                )
            return LocalPlanner(self.world.dynamic_exact, self.world.model, self.world.static_exact)
        if self._global is None:
            self._global = GlobalPlanner(self.world, self.cost)
        return self._global

    def approach_path(self, goal_deg: FloatArray, approach_mm: float) -> FloatArray:
        """Configurations from `approach_mm` above the GOAL down to it (fore-tip vertical)."""
        _, tip = elbow_and_foretip(goal_deg)
        n = max(1, int(math.ceil(approach_mm / APPROACH_STEP_MM)))
        heights = np.linspace(approach_mm, 0.0, n + 1)
        try:
            pts = [
                inverse_kinematics_deg(tip[0] + (0.0, 0.0, h), float(goal_deg[0]))
                for h in heights[:-1]
            ]
        except ValueError as err:  # out of reach: the task cannot have this approach
            raise Infeasible(str(err)) from err
        return np.vstack([*pts, goal_deg])

    def plan(self, task: Task, current_deg: Q | None) -> TaskPlan:
        """Feasibility, path, adaption; raises Infeasible or NoPath with the reason."""
        t0 = time.perf_counter()
        vias = [np.asarray(v, dtype=np.float64) for v in task.via_deg]
        n_moves = len(vias) + 1
        if task.vital and len(task.vital) != n_moves:
            raise Infeasible(f"vital has {len(task.vital)} flags, the task has {n_moves} moves")
        if task.repeat < 1:
            raise Infeasible(f"repeat must be >= 1, got {task.repeat}")
        if not 0.0 <= task.approach_mm <= 50.0:
            raise Infeasible(f"approach_mm must be in [0, 50], got {task.approach_mm}")
        vital = list(task.vital) if task.vital else [True] * n_moves
        goal = np.asarray(task.goal_deg, dtype=np.float64)
        points: list[FloatArray] = []
        names: list[str] = []
        point_vital: list[bool] = []
        lead = 0
        if current_deg is not None:
            points.append(_arm_in_limits(current_deg))
            names.append("the arm's configuration")
        if task.start_deg is not None:
            start = np.asarray(task.start_deg, dtype=np.float64)
            if not points:
                points.append(start)
                names.append("START")
            elif np.abs(start - points[0]).max() > 1e-6:  # first take the arm to START
                points.append(start)
                names.append("START")
                point_vital.append(True)
                lead = 1
        if not points:
            raise Infeasible("no START given and the arm's configuration is unknown (no STATE yet)")
        for i, v in enumerate(vias, start=1):
            points.append(v)
            names.append(f"via point {i}")
        approach = None
        if task.approach_mm > 0:
            self.world.check(goal, "GOAL")
            approach = self.approach_path(goal, task.approach_mm)
            for q in approach[:-1]:
                self.world.check(q, "GOAL approach")
            points.append(approach[0])
            names.append("GOAL approach")
        else:
            points.append(goal)
            names.append("GOAL")
        point_vital += vital
        planned = self._planner().plan(points, names, from_arm=current_deg is not None)
        path = planned.path_deg
        stops = list(planned.task_points)
        adaption = None
        if self.cfg.adapt_rules:
            vital_stops = [0, *[stops[k + 1] for k, v in enumerate(point_vital) if v]]
            adaption = apply_rules(
                path, self.world.blocked, self.world.grid, self.cfg.timing, vital_stops
            )
            path, stops = adaption.path_deg, _remap(stops, planned.path_deg, adaption.path_deg)
        flags = [MoveFlags.IRRELEVANT] * (len(path) - 1)  # post-processing via points: pass through
        for k, stop in enumerate(stops[1:]):
            flags[stop - 1] = MoveFlags.VITAL if point_vital[k] else MoveFlags.NONE
        speeds = [1.0] * len(flags)
        task_points = list(stops)
        if approach is not None:
            for a, b in zip(approach[:-1], approach[1:], strict=True):
                if not self.world.segment_free(a, b):
                    raise Infeasible(f"the straight approach to GOAL collides near {b.tolist()}")
            path = np.vstack([path, approach[1:], approach[-2::-1]])
            n_app = len(approach) - 1
            flags[-1] = MoveFlags.VITAL  # the point above the GOAL
            flags += [MoveFlags.IRRELEVANT] * (n_app - 1) + [MoveFlags.VITAL]  # down to the GOAL
            flags += [MoveFlags.IRRELEVANT] * (n_app - 1) + [MoveFlags.VITAL]  # and lift back
            speeds += [self.cfg.approach_speed] * (2 * n_app)
            task_points[-1] += n_app  # the GOAL itself, below the approach point
        stop_idx = [0, *[i + 1 for i, f in enumerate(flags) if f & MoveFlags.VITAL]]
        t_motion = motion_time_s(path, self.cfg.timing, stop_idx, speeds) if speeds else 0.0
        return TaskPlan(
            task_id=task.task_id,
            path_deg=path,
            task_points=tuple(task_points),
            flags=tuple(flags),
            speeds=tuple(speeds),
            motion_time_s=t_motion,
            plan=planned,
            adaption=adaption,
            plan_ms=1e3 * (time.perf_counter() - t0),
            lead=lead,
        )


ARM_LIMIT_SLACK_DEG = 2.0
"""How far past a joint limit a reported arm configuration is taken as servo overshoot."""


def _arm_in_limits(q_deg: Q) -> FloatArray:
    """The arm's reported configuration, clipped into the joint limits.

    The servo settles within its tolerance of a target on a limit (GOAL at θ1 = 150°
    reads 150.01°); the arm is there, so the plan starts from the nearest in-limit point.
    """
    q = np.asarray(q_deg, dtype=np.float64)
    lo, hi = np.asarray(LOWER_DEG), np.asarray(UPPER_DEG)
    if np.any(q < lo - ARM_LIMIT_SLACK_DEG) or np.any(q > hi + ARM_LIMIT_SLACK_DEG):
        raise Infeasible(f"the arm's configuration {tuple(q.tolist())} is outside the joint limits")
    return np.clip(q, lo, hi)


def _remap(stops: list[int], before: FloatArray, after: FloatArray) -> list[int]:
    """Indices of the same configurations in the adapted path (it only inserts points)."""
    out: list[int] = []
    j = 0
    for s in stops:
        while np.abs(after[j] - before[s]).max() > 1e-9:
            j += 1
        out.append(j)
    return out
