"""Planner benchmark: plan time at 5° and 1°, re-plan after an obstacle change, local planner,
and OMPL RRTConnect + PathSimplifier on the same collision model, next to the dissertation.

    .venv/bin/python bench/planner_bench.py [--queries 10] [--fine-scenes 2] [--skip-fine]

For each shipped scene: the scene's own task, plus `--queries` seeded random queries
(np.random.default_rng(42)) between collision-free configurations.  Both planners see the
same collision model: the scene's BLOCKED units (cell.cspace, exact method) plus the
static environment; OMPL's state validity is the unit of the nearest node and its motion
check samples every 0.25° (so its segments are checked as finely as ours are verified).
Every returned path is then checked at 0.25° against the exact geometry (cell.collision).

Our plan time is search + §6.4 post-processing and string pulling (the issue's target
"including smoothing"); the exact-geometry feasibility check of START and GOAL
(cell.collision, ~10 ms a call, independent of the grid) and the C-space (vision's Data
Processor's job in the cell) are reported separately.  The machine is shared with six
other engineers' test runs (load average 10–20 on 2 cores), so wall time is meaningless:
every figure is CPU time of the planning thread (`time.thread_time`), each query is run
three times and the fastest run counts.  OMPL gets RRTConnect with a 1 s
budget, then PathSimplifier.simplifyMax, three times per query (RRT is random; OMPL's RNG is
seeded with 42 so runs are reproducible): the run
with the median L1 is compared; its time is CPU time of planning + simplifying
(the same clock as our "whole plan CPU ms" column: feasibility + search + smoothing).

Dissertation (§6.6): global planner 1.4 s per path (2-D slices in joint space), local
heuristic planner within 3 s (spheres), on a 1990 PC.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import numpy as np

from cell.collision import clearance_mm
from cell.cspace import blocked_units
from cell.grid import JointGrid, segments_clear
from cell.obstacles import Obstacle, Sphere
from cell.robot import LOWER_DEG, UPPER_DEG, RobotModel
from cell.scene import Scene, load_scene
from cell.static_env import default_cache_dir, static_blocked, static_obstacles
from services.planner.global_planner import GlobalPlanner
from services.planner.local import LocalPlanner
from services.planner.search import NoPath, l1_deg
from services.planner.world import Infeasible, WorldModel

ROOT = Path(__file__).resolve().parents[1]
SCENES = [
    "s6_6_point_object.toml",
    "two_obstacles.toml",
    "fig4_5_upright_cylinder.toml",
    "unknown_height.toml",
]
CHECK_DEG = 0.25


def cached_units(obstacles: tuple[Obstacle, ...], grid: JointGrid, tag: str) -> np.ndarray:
    """Scene C-space, cached on disk next to the static environment (1° takes minutes)."""
    key = hashlib.sha256(f"{tag}{obstacles!r}{grid!r}".encode()).hexdigest()[:16]
    path = default_cache_dir() / f"bench-{key}.npy"
    if path.exists():
        return np.load(path)
    units = blocked_units(obstacles, grid)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, units)
    return units


def dense(path: np.ndarray) -> np.ndarray:
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(np.ceil(np.abs(b - a).max() / CHECK_DEG)))
        out.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def touches(path: np.ndarray, obstacles: list[Obstacle]) -> bool:
    return bool((clearance_mm(dense(path), obstacles, RobotModel()) <= 0).any())


def queries(world: WorldModel, scene: Scene, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The scene's task, then random pairs of free configurations whose straight segment is
    BLOCKED (so that every query needs a real detour, not just the direct move)."""
    out = []
    if scene.task is not None:
        out.append(np.array([scene.task.start_deg, scene.task.goal_deg], dtype=float))
    while len(out) < n + (scene.task is not None):
        q = rng.uniform(LOWER_DEG, UPPER_DEG, size=(2, 3))
        idx = world.grid.nearest(q)
        if world.blocked[idx[:, 0], idx[:, 1], idx[:, 2]].any():
            continue
        if segments_clear(world.blocked, world.grid, q[0], q[1])[0]:
            continue
        if (world.clearance_mm(q) > 0).all():
            out.append(q)
    return out


def ompl_plan(
    blocked: np.ndarray, grid: JointGrid, q: np.ndarray
) -> tuple[np.ndarray | None, float]:
    """RRTConnect + PathSimplifier on the grid's units; (path or None, seconds)."""
    from ompl import base as ob
    from ompl import geometric as og

    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i, (lo, hi) in enumerate(zip(LOWER_DEG, UPPER_DEG, strict=True)):
        bounds.setLow(i, lo)
        bounds.setHigh(i, hi)
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    lo = np.asarray(LOWER_DEG)
    shape = np.asarray(grid.shape) - 1

    def valid(s: object) -> bool:
        idx = np.clip(
            np.rint((np.array([s[0], s[1], s[2]]) - lo) / grid.step_deg), 0, shape
        ).astype(int)  # type: ignore[index]
        return not bool(blocked[idx[0], idx[1], idx[2]])

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(CHECK_DEG / space.getMaximumExtent())
    start, goal = space.allocState(), space.allocState()
    for j in range(3):
        start[j], goal[j] = float(q[0, j]), float(q[1, j])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si))
    t0 = time.process_time()
    solved = ss.solve(1.0)
    if not bool(solved) or "Exact" not in str(solved):
        return None, time.process_time() - t0
    path = ss.getSolutionPath()
    og.PathSimplifier(si).simplifyMax(path)
    dt = time.process_time() - t0
    return np.array(
        [[path.getState(i)[j] for j in range(3)] for i in range(path.getStateCount())]
    ), dt


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def bench_scene(
    name: str, step: float, n_queries: int, with_ompl: bool, rows: list[str], verbose: bool = False
) -> dict[str, float]:
    scene = load_scene(ROOT / "scenes" / name)
    grid = JointGrid(step)
    t0 = time.perf_counter()
    static = static_blocked(grid)
    t1 = time.perf_counter()
    dyn = cached_units(scene.obstacles, grid, name)
    world = WorldModel.static_only(grid, static, static_obstacles()).with_obstacles(
        scene.obstacles, dyn
    )
    exact = [*static_obstacles(), *scene.obstacles]
    rng = np.random.default_rng(42)
    qs = queries(world, scene, n_queries, rng)
    ours_ms, cpu_ms, feas_ms, ompl_ms, ratio = [], [], [], [], []
    search_ms, smooth_ms = [], []
    wins = touched = ompl_touched = failed = 0
    planner = GlobalPlanner(world, clock=time.thread_time)
    for q in qs:
        runs, cpu = [], []
        try:
            for _ in range(3):
                c0 = time.process_time()
                runs.append(planner.plan(list(q)))
                cpu.append(1e3 * (time.process_time() - c0))
        except (NoPath, Infeasible):
            failed += 1
            continue
        fastest = min(runs, key=lambda r: r.timings_ms["search"] + r.timings_ms["smoothing"])
        ours_ms.append(fastest.timings_ms["search"] + fastest.timings_ms["smoothing"])
        search_ms.append(fastest.timings_ms["search"])
        smooth_ms.append(fastest.timings_ms["smoothing"])
        cpu_ms.append(min(cpu))
        if verbose:
            print(
                f"    {np.round(q, 1).tolist()}: {ours_ms[-1]:.2f} ms, "
                f"{runs[0].expanded} expanded, "
                f"L1 {l1_deg(runs[0].path_deg):.0f}",
                file=sys.stderr,
            )
        feas_ms.append(min(r.timings_ms["feasibility"] for r in runs))
        ours = runs[0].path_deg
        touched += touches(ours, exact)
        if with_ompl:
            tries = [
                ompl_plan(world.blocked, grid, q) for _ in range(3)
            ]  # RRT is random: median run
            tries = sorted((t for t in tries if t[0] is not None), key=lambda t: l1_deg(t[0]))
            if not tries:
                continue
            theirs, dt = tries[len(tries) // 2]
            ompl_ms.append(1e3 * dt)
            ompl_touched += sum(touches(t[0], exact) for t in tries)
            a, b = l1_deg(ours), l1_deg(theirs)
            ratio.append(a / b if b > 0 else 1.0)
            wins += a <= b + 1e-6
    med = _median(ours_ms)
    worst = max(ours_ms, default=float("nan"))
    line = (
        f"| {name} | {step:g}° | {1e3 * (t1 - t0):.0f} | {len(ours_ms)} | {med:.2f} | "
        f"{_median(search_ms):.2f} | {_median(smooth_ms):.2f} | "
        f"{_median(cpu_ms):.2f} | {worst:.1f} | {_median(feas_ms):.1f} | {touched} |"
    )
    if with_ompl:
        wins_text = f"{wins}/{len(ratio)}"
        line += f" {_median(ompl_ms):.1f} | {_median(ratio):.2f} | {wins_text} | {ompl_touched} |"
    rows.append(line)
    return {"median_ms": med, "failed": failed}


def bench_replan(step: float, rows: list[str]) -> None:
    """The §6.6 point object moves: new C-space (vision's job), new planner, new plan."""
    grid = JointGrid(step)
    static = static_blocked(grid)
    base = WorldModel.static_only(grid, static, static_obstacles())
    before = Sphere((0.0, 210.0, 50.0), 0.0, name="point object")
    after = Sphere((0.0, 250.0, 0.0), 20.0, name="point object moved")
    GlobalPlanner(base.with_obstacles([before], cached_units((before,), grid, "replan"))).plan(
        [(30, 5, 100), (140, 5, 105)]
    )
    t0 = time.thread_time()
    units = cached_units((after,), grid, "replan") if step < 5 else blocked_units([after], grid)
    t1 = time.thread_time()
    world = base.with_obstacles([after], units, version=1)
    result = GlobalPlanner(world, clock=time.thread_time).plan([(30, 5, 100), (140, 5, 105)])
    t2 = time.thread_time()
    rows.append(
        f"| re-plan after the obstacle moved | {step:g}° | C-space {1e3 * (t1 - t0):.0f} ms"
        f"{' (cached)' if step < 5 else ''} | new world + plan {1e3 * (t2 - t1):.1f} ms "
        f"(feasibility {result.timings_ms['feasibility']:.1f}, "
        f"search {result.timings_ms['search']:.1f}, "
        f"smoothing {result.timings_ms['smoothing']:.1f}) | 1.4 s |"
    )


def bench_local(rows: list[str]) -> None:
    for name in SCENES[:2]:
        scene = load_scene(ROOT / "scenes" / name)
        assert scene.task is not None
        planner = LocalPlanner(scene.obstacles)
        t0 = time.thread_time()
        try:
            result = planner.plan([scene.task.start_deg, scene.task.goal_deg])
            hit = touches(result.path_deg, [*static_obstacles(), *scene.obstacles])
            ok = f"L1 {result.l1_deg:.0f}°, touches: {hit}"
        except (NoPath, Infeasible) as err:
            ok = f"no path ({err})"
        rows.append(
            f"| local heuristic, {name} | {1e3 * (time.thread_time() - t0):.1f} ms | {ok} | 3 s |"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=10)
    parser.add_argument("--fine-scenes", type=int, default=2, help="scenes also run at 1°")
    parser.add_argument("--skip-fine", action="store_true")
    parser.add_argument("--no-ompl", action="store_true")
    parser.add_argument("--verbose", action="store_true", help="per-query figures on stderr")
    args = parser.parse_args()
    if not args.no_ompl:
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_ERROR)
        ou.RNG.setSeed(42)  # reproducible RRT runs, so two bench runs compare the same OMPL paths
    header = (
        "| scene | grid | static load ms | plans | ours median ms | search median ms "
        "| smoothing median ms | whole plan ms | ours max ms "
        "| feasibility ms | ours touching |"
        + (
            ""
            if args.no_ompl
            else " OMPL median ms | L1 ours/OMPL (median) | ours ≤ OMPL | OMPL touching |"
        )
    )
    rows = [header, "|" + "---|" * (header.count("|") - 1)]
    steps = [5.0] + ([] if args.skip_fine else [1.0])
    for step in steps:
        for name in SCENES[: (len(SCENES) if step == 5.0 else args.fine_scenes)]:
            print(f"... {name} at {step:g}°", file=sys.stderr, flush=True)
            bench_scene(name, step, args.queries, not args.no_ompl, rows, args.verbose)
    print("\n".join(rows))
    print(
        "\ndissertation: global 1.4 s per path, local 3 s (§6.6); "
        "targets: < 5 ms at 5°, < 300 ms at 1°\n"
    )
    other = ["| what | grid | ours | | dissertation |", "|---|---|---|---|---|"]
    for step in steps:
        bench_replan(step, other)
    print("\n".join(other))
    local = ["\n| what | time | result | dissertation |", "|---|---|---|---|"]
    bench_local(local)
    print("\n".join(local))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
