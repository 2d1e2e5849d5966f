"""`workcell planner | plan | task`: the planner daemon, offline planning, and sending a task.

workcell planner [--config F] [--step DEG] [--static FILE] [--print-config] [bus options]
workcell plan --scene FILE [--from t1,t2,t3 --to t1,t2,t3] [--step DEG]
              [--planner global|local] [--metric l1|time] [--no-adapt] [--json]
workcell task --goal t1,t2,t3 [--start …] [--via …]… [--vital 1,0,…] [--repeat N]
              [--approach MM] [--timeout S] [bus options]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.scene import load_scene
from cell.static_env import static_blocked, static_obstacles
from protocol.codes import Code
from protocol.errors import WorkcellError
from protocol.messages import Q, Task, TaskResult
from protocol.runtime import (
    add_bus_arguments,
    bus_config_from_args,
    configure_logging,
    joint_angles,
    open_bus,
)
from protocol.tomlconfig import add_print_config_argument
from services.planner.config import PLANNERS, PlannerConfig, config_toml, load_config
from services.planner.search import Metric, NoPath
from services.planner.tasks import TaskPlanner
from services.planner.world import Infeasible, WorldModel

log = logging.getLogger(__name__)


def parse_vital(text: str) -> tuple[bool, ...]:
    """ "1,0,1" → per-move vital flags."""
    flags = [p.strip() for p in text.split(",") if p.strip()]
    if not flags or any(f not in ("0", "1") for f in flags):
        raise argparse.ArgumentTypeError(f"--vital wants 0/1 per move, e.g. 1,0,1, got {text!r}")
    return tuple(f == "1" for f in flags)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", type=Path, default=None, help="planner TOML (default: built-in)"
    )
    parser.add_argument(
        "--step",
        dest="step_deg",
        type=float,
        default=None,
        metavar="DEG",
        help="grid step (default 5)",
    )
    parser.add_argument(
        "--static",
        dest="static_file",
        type=Path,
        default=None,
        metavar="FILE",
        help="static-environment polyhedra (default: the bench top alone)",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv debug)"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings only")


def _config(args: argparse.Namespace, **extra: Any) -> PlannerConfig:
    cfg = load_config(args.config)
    changes = {
        k: v
        for k, v in (("step_deg", args.step_deg), ("static_file", args.static_file), *extra.items())
        if v is not None
    }
    return dataclasses.replace(cfg, **changes)


# ---------------------------------------------------------------------------- planner


def planner_main(argv: list[str]) -> int:
    """`workcell planner`: run the daemon."""
    from services.planner.app import run

    parser = argparse.ArgumentParser(
        prog="workcell planner", description="The planner daemon (§3.3 main computer)."
    )
    _common(parser)
    add_print_config_argument(parser)
    add_bus_arguments(parser)
    args = parser.parse_args(argv[1:])
    configure_logging(-1 if args.quiet else args.verbose)
    try:
        cfg = _config(args, bus=bus_config_from_args(args))
    except ValueError as err:
        log.error("bad configuration: %s", err)
        return 2
    if args.print_config:
        print(config_toml(cfg), end="")
        return 0
    asyncio.run(run(cfg))
    return 0


# ---------------------------------------------------------------------------- plan


def plan_offline(
    cfg: PlannerConfig, scene_path: Path, start: Q | None, goal: Q | None
) -> dict[str, Any]:
    """Plan one scene's task; the --json document."""
    scene = load_scene(scene_path)
    if (start is None or goal is None) and scene.task is None:
        raise Infeasible(f"{scene_path} has no [task]: give --from and --to")
    start = start if start is not None else scene.task.start_deg  # type: ignore[union-attr]
    goal = goal if goal is not None else scene.task.goal_deg  # type: ignore[union-attr]
    via = scene.task.via_deg if scene.task is not None and start == scene.task.start_deg else ()
    grid = JointGrid(cfg.step_deg)
    t0 = time.perf_counter()
    static = static_blocked(grid, cfg.robot, cfg.static_file, cfg.cache_dir)
    t1 = time.perf_counter()
    dynamic = blocked_units(scene.obstacles, grid, cfg.robot)
    t2 = time.perf_counter()
    world = WorldModel.static_only(
        grid, static, static_obstacles(cfg.static_file), cfg.robot
    ).with_obstacles(scene.obstacles, dynamic)
    plan = TaskPlanner(cfg, world).plan(Task(0, goal, start, tuple(via)), None)
    path = plan.path_deg
    timings = {
        "static_ms": 1e3 * (t1 - t0),
        "cspace_ms": 1e3 * (t2 - t1),
        "search_ms": plan.plan.timings_ms.get("search", 0.0),
        "smoothing_ms": plan.plan.timings_ms.get("smoothing", 0.0),
        "plan_ms": plan.plan_ms,
    }
    return {
        "scene": str(scene_path),
        "planner": cfg.planner,
        "metric": cfg.metric.value,
        "step_deg": cfg.step_deg,
        "path": [[round(float(v), 6) for v in p] for p in path],
        "cost": {
            "l1_deg": float(np.abs(np.diff(path, axis=0)).sum()),
            "max_joint_deg": float(np.abs(np.diff(path, axis=0)).max(axis=1).sum())
            if len(path) > 1
            else 0.0,
        },
        "motion_time_s": plan.motion_time_s,
        "adapted": [list(a) for a in plan.adaption.applied] if plan.adaption else [],
        "expanded": plan.plan.expanded,
        "timings_ms": timings,
    }


def plan_main(argv: list[str]) -> int:
    """`workcell plan`: plan a scene's task offline and print it."""
    parser = argparse.ArgumentParser(
        prog="workcell plan", description="Plan a path offline for a scene."
    )
    parser.add_argument("--scene", type=Path, required=True, help="scene TOML (cell.scene format)")
    parser.add_argument("--from", dest="start", type=joint_angles, default=None, metavar="t1,t2,t3")
    parser.add_argument("--to", dest="goal", type=joint_angles, default=None, metavar="t1,t2,t3")
    parser.add_argument("--planner", choices=PLANNERS, default=None)
    parser.add_argument("--metric", choices=[m.value for m in Metric], default=None)
    parser.add_argument("--no-adapt", action="store_true", help="skip the §8.6 rules")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    _common(parser)
    args = parser.parse_args(argv[1:])
    configure_logging(-1 if args.quiet or args.json else args.verbose)
    try:
        cfg = _config(
            args,
            planner=args.planner,
            metric=Metric(args.metric) if args.metric else None,
            adapt_rules=False if args.no_adapt else None,
        )
        doc = plan_offline(cfg, args.scene, args.start, args.goal)
    except (Infeasible, NoPath) as err:
        print(f"workcell plan: no path: {err}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as err:
        print(f"workcell plan: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(doc))
        return 0
    print(
        f"{doc['scene']}: {doc['planner']} planner, {doc['metric']} metric, "
        f"{doc['step_deg']:g}° grid"
    )
    for i, p in enumerate(doc["path"]):
        print(f"  {i:2d}  θ1 {p[0]:8.2f}  θ2 {p[1]:7.2f}  θ3 {p[2]:7.2f}")
    c, t = doc["cost"], doc["timings_ms"]
    print(
        f"cost: L1 {c['l1_deg']:.1f}°, largest-joint {c['max_joint_deg']:.1f}°; "
        f"motion time {doc['motion_time_s']:.2f} s"
    )
    print(
        f"timings: static {t['static_ms']:.1f} ms, C-space {t['cspace_ms']:.1f} ms, "
        f"search {t['search_ms']:.1f} ms, "
        f"smoothing {t['smoothing_ms']:.1f} ms, whole plan {t['plan_ms']:.1f} ms"
    )
    return 0


# ---------------------------------------------------------------------------- task


async def send_task(args: argparse.Namespace, task: Task) -> TaskResult:
    """Send a TASK to the planner and wait for its TASK-RESULT.

    Raises:
        TimeoutError: no answer within args.timeout.
    """
    async with open_bus(bus_config_from_args(args), "operator") as bus:
        async with bus.subscribe(Code.TASK_RESULT, sender="planner") as inbox:
            await bus.wait_matched("planner", Code.TASK, args.timeout)
            await bus.send("planner", task)
            async with asyncio.timeout(args.timeout):
                async for env in inbox:
                    msg = env.message
                    if isinstance(msg, TaskResult) and msg.task_id == task.task_id:
                        return msg
    raise WorkcellError("the planner's subscription ended before it answered")


def task_main(argv: list[str]) -> int:
    """`workcell task`: send a task to a running planner and print the answer."""
    parser = argparse.ArgumentParser(
        prog="workcell task", description="Send a task to a running planner."
    )
    parser.add_argument("--goal", type=joint_angles, required=True, metavar="t1,t2,t3")
    parser.add_argument(
        "--start",
        type=joint_angles,
        default=None,
        metavar="t1,t2,t3",
        help="default: where the arm is",
    )
    parser.add_argument("--via", type=joint_angles, action="append", default=[], metavar="t1,t2,t3")
    parser.add_argument(
        "--vital", type=parse_vital, default=(), metavar="1,0,…", help="one flag per move"
    )
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument(
        "--approach", type=float, default=0.0, metavar="MM", help="§6.2 approach from above"
    )
    parser.add_argument(
        "--id", dest="task_id", type=int, default=None, help="task id (default: from the clock)"
    )
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S")
    parser.add_argument("--json", action="store_true")
    add_bus_arguments(parser)
    args = parser.parse_args(argv[1:])
    configure_logging(-1)
    task_id = args.task_id if args.task_id is not None else int(time.time() * 1000) % 2_000_000_000
    task = Task(
        task_id,
        args.goal,
        args.start,
        tuple(args.via),
        tuple(args.vital),
        args.repeat,
        args.approach,
    )
    try:
        result = asyncio.run(send_task(args, task))
    except TimeoutError:
        print(f"workcell task: no TASK-RESULT within {args.timeout:g} s", file=sys.stderr)
        return 3
    except WorkcellError as err:
        print(f"workcell task: {err}", file=sys.stderr)
        return 3
    if args.json:
        print(json.dumps(dataclasses.asdict(result)))
    elif result.ok:
        print(
            f"task {result.task_id}: planned in {result.plan_ms:.1f} ms, "
            f"{result.motion_time_s:.2f} s of motion"
        )
        for p in result.path_deg:
            print(f"  θ1 {p[0]:8.2f}  θ2 {p[1]:7.2f}  θ3 {p[2]:7.2f}")
    else:
        print(f"task {result.task_id} refused: {result.reason}")
    return 0 if result.ok else 1


def main(argv: list[str]) -> int:
    """Dispatch on argv[0] (the `workcell` command name)."""
    commands = {"planner": planner_main, "plan": plan_main, "task": task_main}
    if not argv or argv[0] not in commands:
        print(
            f"services.planner.cli: command must be one of {', '.join(commands)}", file=sys.stderr
        )
        return 2
    return commands[argv[0]](argv)
