"""The operator (services/cellup/operator.py): one implementation for `workcell up` and
`workcell operator`.  On a memory bus with a stand-in planner and controller (the logic),
and as a subprocess against a real cell (the compose service's command)."""

from __future__ import annotations

import asyncio
import sys
import time

import pytest

from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import State, Task, TaskResult
from protocol.transport.memory import MemoryTransport
from services.cellup.operator import BusFeed, Operator
from services.cellup.runner import Cell, CellOptions
from services.cellup.supervisor import workcell_argv
from tests.e2e.conftest import FAST_START, SHORT_DEMO

TIMEOUT_S = 10.0
PARK = (0.0, 0.0, 180.0)


def state(mode: str) -> State:
    return State(time.time(), PARK, PARK, (128, 128, 128), mode, 0, 0)


async def test_a_task_waits_for_the_calibration_and_an_unanswered_one_is_sent_again() -> None:
    hub = MemoryTransport("operator-test")
    async with hub:
        operator_bus, planner, controller = (
            Bus(hub, party=p) for p in ("operator", "planner", "controller")
        )
        feed = BusFeed(operator_bus)
        waiting = asyncio.Event()

        def say(text: str) -> None:
            if text == "task 3 waits for the controller's calibration":
                waiting.set()

        operator = Operator(operator_bus, feed, say)
        heard: list[Task] = []

        async def planner_answers_the_second() -> None:
            async with planner.subscribe(Code.TASK, sender="operator") as tasks:
                async for env in tasks:
                    assert isinstance(env.message, Task)
                    heard.append(env.message)
                    if len(heard) == 2:  # the first TASK is "lost"
                        await planner.send("operator", TaskResult(env.message.task_id, True, ""))

        async with asyncio.TaskGroup() as tg:
            hearing = tg.create_task(feed.run())
            answering = tg.create_task(planner_answers_the_second())
            await controller.wait_matched("planner", Code.STATE, TIMEOUT_S)
            await controller.send("planner", state("calibrating"))
            play = tg.create_task(operator.run_tasks([(0.0, Task(3, (90.0, 0.0, 180.0)))], 0.0))
            async with asyncio.timeout(TIMEOUT_S):
                await waiting.wait()
            assert heard == []  # not while calibrating
            await controller.send("planner", state("idle-task"))
            async with asyncio.timeout(3 * TIMEOUT_S):
                (result,) = await play
            assert result.ok and result.task_id == 3 and len(heard) == 2
            hearing.cancel()
            answering.cancel()


@pytest.mark.slow
async def test_workcell_operator_plays_the_scenarios_task_to_a_running_cell() -> None:
    """The compose service's command, against a cell whose launcher sends nothing itself."""
    options = CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="e2e-operator")
    async with Cell(options) as cell, cell.messages(Code.TASK_RESULT) as results:
        argv = workcell_argv(
            [
                "operator",
                "--scenario",
                str(SHORT_DEMO),
                "--mode",
                "client",
                "--connect",
                cell.endpoint,
                "--cell",
                "e2e-operator",
                "--credentials",
                cell.command.credentials or "",
            ]
        )
        proc = await asyncio.create_subprocess_exec(*argv, stdout=sys.stderr, stderr=sys.stderr)
        async with asyncio.timeout(60):
            status = await proc.wait()
        assert status == 0
        async with asyncio.timeout(TIMEOUT_S):
            result = await results.get()
        assert isinstance(result, TaskResult) and result.ok
