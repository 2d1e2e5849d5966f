"""Send one task to a running cell and wait for its TASK-RESULT.

    python examples/send_task.py --goal 120 20 150                 # a cell on this machine
    python examples/send_task.py --goal 120 20 150 --connect tcp/127.0.0.1:7447 --cell rm501

It joins as the cell's `operator` (the party that may send TASK to the planner; its password
comes from the cell's users file, `workcell up` makes it on first use), sends the task, and
prints the planner's answer: the path and its planned motion time, or why it was refused.
"""

from __future__ import annotations

import argparse
import asyncio

from protocol.codes import Code
from protocol.messages import Task, TaskResult
from protocol.runtime import add_bus_arguments, bus_config_from_args, open_bus


async def send(args: argparse.Namespace) -> TaskResult:
    config = bus_config_from_args(args)
    async with open_bus(config, "operator") as bus:
        async with bus.subscribe(Code.TASK_RESULT, sender="planner") as results:
            await bus.wait_matched("planner", Code.TASK, timeout_s=10.0)  # the planner hears us
            task = Task(task_id=args.task_id, goal_deg=tuple(args.goal))
            await bus.send("planner", task)
            async with asyncio.timeout(args.timeout):
                async for envelope in results:
                    result = envelope.message
                    if isinstance(result, TaskResult) and result.task_id == task.task_id:
                        return result
    raise TimeoutError("no TASK-RESULT")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--goal", type=float, nargs=3, required=True, metavar=("T1", "T2", "T3"))
    parser.add_argument("--task-id", type=int, default=100)
    parser.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for the answer"
    )
    add_bus_arguments(parser)
    result = asyncio.run(send(parser.parse_args()))
    if result.ok:
        print(
            f"task {result.task_id} accepted: {len(result.path_deg)} via points, "
            f"{result.motion_time_s:.2f} s of motion, planned in {result.plan_ms:.1f} ms"
        )
        return 0
    print(f"task {result.task_id} refused: {result.reason}")
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
