"""World model feasibility, the §6.6 example, seeded random queries checked at 0.25°, tasks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cell.collision import clearance_mm, in_collision
from cell.cspace import blocked_units, bounded_height
from cell.grid import JointGrid, segments_clear
from cell.obstacles import Cylinder, HalfSpace, Obstacle
from cell.robot import RobotModel, elbow_and_foretip, inverse_kinematics_deg
from cell.scene import load_scene
from protocol.messages import MoveFlags, Task
from services.planner.config import PlannerConfig
from services.planner.global_planner import GlobalPlanner
from services.planner.local import LocalPlanner
from services.planner.search import NoPath
from services.planner.tasks import TaskPlanner
from services.planner.world import Infeasible, WorldModel

SCENES = Path(__file__).resolve().parents[2] / "scenes"
GRID = JointGrid(5.0)

# Figures 6.17–6.28: the configurations of the dissertation's path around the point object.
DISSERTATION_6_6 = np.array(
    [
        [30, 5, 100],
        [45, 5, 100],
        [65, 10, 100],
        [65, 15, 105],
        [65, 20, 115],
        [75, 30, 120],
        [90, 30, 120],
        [105, 30, 120],
        [125, 25, 120],
        [130, 15, 115],
        [135, 10, 110],
        [140, 5, 105],
    ],
    dtype=float,
)


@pytest.fixture(scope="module")
def static_units() -> np.ndarray:
    return blocked_units([HalfSpace()], GRID)


def scene_world(name: str, static_units: np.ndarray) -> tuple[WorldModel, tuple[Obstacle, ...]]:
    scene = load_scene(SCENES / name)
    dyn = blocked_units(scene.obstacles, GRID)
    return WorldModel.static_only(GRID, static_units).with_obstacles(
        scene.obstacles, dyn
    ), scene.obstacles


def dense(path: np.ndarray, step_deg: float = 0.25) -> np.ndarray:
    """The path's segments sampled so that no joint moves more than `step_deg`."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(np.ceil(np.abs(b - a).max() / step_deg)))
        out.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def test_feasibility_refuses_with_reasons(static_units: np.ndarray) -> None:
    world = WorldModel.static_only(GRID, static_units)
    with pytest.raises(Infeasible, match="GOAL .* outside the joint limits"):
        world.check((0, 0, 200), "GOAL")
    with pytest.raises(Infeasible, match="via point 1 .* collides with bench"):
        world.check((0, -30, 90), "via point 1")  # forearm folded down into the bench
    assert in_collision(np.array([[0, -30, 90]]), [HalfSpace()])[0]


def test_valid_configuration_in_a_blocked_unit_is_joined_by_a_checked_segment(
    static_units: np.ndarray,
) -> None:
    world, obstacles = scene_world("s6_6_point_object.toml", static_units)
    rng = np.random.default_rng(42)
    q = rng.uniform((30, -30, 90), (150, 110, 180), size=(20000, 3))
    idx = GRID.nearest(q)
    in_blocked = world.blocked[idx[:, 0], idx[:, 1], idx[:, 2]]
    free = world.clearance_mm(q) > 5.0
    candidates = q[in_blocked & free]
    assert len(candidates) > 10  # the unit test is conservative near every C-obstacle
    joined = 0
    for c in candidates[:10]:
        try:
            anchor = world.anchor(c, "START")
        except Infeasible:
            continue
        joined += 1
        assert anchor.joined and not world.blocked[tuple(anchor.node_idx)]
        seg = dense(np.vstack([c, GRID.angles(anchor.node_idx)[0]]))
        assert (clearance_mm(seg, (*obstacles, HalfSpace())) > 0).all()
    assert joined >= 5


def test_section_6_6_example_around_the_point_object(
    static_units: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    world, obstacles = scene_world("s6_6_point_object.toml", static_units)
    result = GlobalPlanner(world).plan([(30, 5, 100), (140, 5, 105)])
    path = result.path_deg
    all_obstacles = (*obstacles, HalfSpace())
    ours_gap = clearance_mm(dense(path), all_obstacles)
    theirs_gap = clearance_mm(dense(DISSERTATION_6_6), all_obstacles)
    theirs_l1 = float(np.abs(np.diff(DISSERTATION_6_6, axis=0)).sum())
    with capsys.disabled():
        print("\n§6.6 around the point object (0, 210, 50), 5° grid")
        print(
            f"  ours:         {len(path)} via points, L1 {result.l1_deg:.0f}°, "
            f"max-joint {result.max_joint_deg:.0f}°, "
            f"least clearance {ours_gap.min():.1f} mm, search {result.timings_ms['search']:.1f} ms"
        )
        print(
            f"  dissertation: {len(DISSERTATION_6_6)} configurations, L1 {theirs_l1:.0f}°, "
            "least clearance under "
            f"our model {theirs_gap.min():.1f} mm (figs 6.17–6.28; 1.4 s per plan)"
        )
        for p in path:
            print(f"    {p[0]:7.2f} {p[1]:7.2f} {p[2]:7.2f}")
    assert np.allclose(path[0], (30, 5, 100)) and np.allclose(path[-1], (140, 5, 105))
    assert (ours_gap > 0).all()
    assert segments_clear(world.blocked, GRID, path[:-1], path[1:]).all()
    # The direct move passes through the object: the planner must go around it.
    assert (
        clearance_mm(dense(np.array([[30, 5, 100], [140, 5, 105]], float)), all_obstacles) <= 0
    ).any()
    if (theirs_gap > 0).all():  # where their path is valid in our model too, ours is no longer
        assert result.l1_deg <= theirs_l1 + 1e-9


@pytest.mark.parametrize("scene", ["s6_6_point_object.toml", "two_obstacles.toml"])
def test_seeded_random_queries_never_touch_an_obstacle_at_quarter_degree(
    static_units: np.ndarray, scene: str
) -> None:
    world, obstacles = scene_world(scene, static_units)
    every = (*obstacles, HalfSpace())
    planner = GlobalPlanner(world)
    rng = np.random.default_rng(42)
    planned = refused = 0
    while planned < 15:
        q = rng.uniform((-150, -30, 90), (150, 110, 180), size=(2, 3))
        if (clearance_mm(q, every) <= 0).any():
            continue
        try:
            result = planner.plan(list(q))
        except (NoPath, Infeasible):
            refused += 1
            assert refused < 15
            continue
        planned += 1
        assert not in_collision(dense(result.path_deg), every).any()


def test_local_planner_goes_around_the_sphere() -> None:
    scene = load_scene(SCENES / "s6_6_point_object.toml")
    result = LocalPlanner(scene.obstacles).plan([(30, 5, 100), (140, 5, 105)])
    assert len(result.path_deg) > 2
    assert not in_collision(dense(result.path_deg), (*scene.obstacles, HalfSpace())).any()


def test_local_planner_plans_round_an_obstacle_of_unknown_height() -> None:
    """Vision's unknown object is an upright cylinder of infinite height: one sphere round it
    would block the shoulder in every configuration; the stack up to the arm's reach does not."""
    column = Cylinder((0.0, 310.0), 60.0, math.inf)
    result = LocalPlanner([column]).plan([(30, 40, 140), (150, 40, 140)])  # the arm folded
    bounded = bounded_height(column, RobotModel())
    assert not in_collision(dense(result.path_deg), (bounded, HalfSpace())).any()


def test_inverse_kinematics_round_trip() -> None:
    rng = np.random.default_rng(42)
    q = rng.uniform((-150, 0, 95), (150, 110, 179), size=(50, 3))
    _, tip = elbow_and_foretip(q)
    back = np.vstack([inverse_kinematics_deg(t, float(a[0])) for t, a in zip(tip, q, strict=True)])
    _, tip2 = elbow_and_foretip(back)
    assert np.allclose(tip, tip2, atol=1e-6)
    with pytest.raises(ValueError, match="reach"):
        inverse_kinematics_deg((500.0, 0.0, 0.0))


def test_task_with_approach_vital_flags_and_locus(static_units: np.ndarray) -> None:
    world, _ = scene_world("two_obstacles.toml", static_units)
    cfg = PlannerConfig()
    goal = (150.0, 0.0, 150.0)
    task = Task(
        7,
        goal,
        (30.0, 0.0, 150.0),
        via_deg=((90.0, 40.0, 150.0),),
        vital=(False, True),
        approach_mm=10.0,
    )
    plan = TaskPlanner(cfg, world).plan(task, None)
    _, tip_goal = elbow_and_foretip(goal)
    top = plan.path_deg[plan.task_points[-1] - 10]  # 10 moves of 1 mm up from the GOAL
    _, tip_top = elbow_and_foretip(top)
    assert tip_top[0] - tip_goal[0] == pytest.approx([0.0, 0.0, 10.0], abs=1e-6)
    assert np.allclose(plan.path_deg[plan.task_points[-1]], goal)
    assert plan.speeds[-1] == pytest.approx(1 / 3) and plan.speeds[0] == 1.0
    via_move = plan.task_points[1] - 1
    assert plan.flags[via_move] == MoveFlags.NONE  # the non-vital via point
    locus, ends = plan.locus(1, cfg.intermediate_step_deg)
    assert np.abs(np.diff([m.q_deg for m in locus.moves], axis=0)).max() <= 5.0 + 1e-9
    assert (
        locus.moves[ends[0]].flags == MoveFlags.NONE
        and locus.moves[ends[1]].flags == MoveFlags.VITAL
    )
    assert np.allclose(locus.moves[-1].q_deg, top)  # lifted back (the §6.2 retreat)


def test_task_refusals_name_the_reason(static_units: np.ndarray) -> None:
    world = WorldModel.static_only(GRID, static_units)
    planner = TaskPlanner(PlannerConfig(), world)
    with pytest.raises(Infeasible, match="configuration is unknown"):
        planner.plan(Task(1, (90.0, 0.0, 180.0)), None)
    with pytest.raises(Infeasible, match="vital has 3 flags"):
        planner.plan(Task(1, (90.0, 0.0, 180.0), vital=(True, True, True)), (0.0, 0.0, 180.0))
    with pytest.raises(Infeasible, match="GOAL .* collides"):
        planner.plan(Task(1, (0.0, -30.0, 90.0)), (0.0, 0.0, 180.0))
    # Servo overshoot past a limit (GOAL at 150° reads 150.01°) is the arm at the limit ...
    plan = planner.plan(Task(1, (90.0, 0.0, 180.0)), (150.0125, 4.6, 99.8))
    assert np.allclose(plan.path_deg[0], (150.0, 4.6, 99.8))
    # ... far past it is a fault, refused.
    with pytest.raises(Infeasible, match="arm's configuration .* outside the joint limits"):
        planner.plan(Task(1, (90.0, 0.0, 180.0)), (155.0, 4.6, 99.8))


def test_the_arm_inside_a_unit_vision_blocked_can_leave_it(static_units: np.ndarray) -> None:
    """Vision's units are conservative: the arm may sit in one and must still get a path out;
    a START chosen by the operator there is refused."""
    arm = np.array([30.0, 5.0, 100.0])
    vision = GRID.empty()
    node = GRID.nearest(arm)[0]
    vision[node[0] - 1 : node[0] + 2, node[1] - 1 : node[1] + 2, node[2] - 1 : node[2] + 2] = True
    world = WorldModel.static_only(GRID, static_units).with_vision(vision, 1)
    planner = TaskPlanner(PlannerConfig(), world)
    plan = planner.plan(Task(1, (140.0, 5.0, 105.0)), (30.0, 5.0, 100.0))
    path = plan.path_deg
    assert np.allclose(path[0], arm) and np.allclose(path[-1], (140, 5, 105))
    assert segments_clear(world.blocked, GRID, path[1:-1], path[2:]).all()  # all but the way out
    assert not world.blocked[tuple(GRID.nearest(path[1])[0])]
    with pytest.raises(Infeasible, match="BLOCKED by vision"):
        planner.plan(Task(2, (140.0, 5.0, 105.0), start_deg=(30.0, 5.0, 100.0)), None)
