"""After a collision (§9.6) the task is not dropped: once the controller has backed off and
holds, the rest of it is re-planned from there and resumed; if it never holds, the task
fails with the collision's reason.  And one planning task: a plan overtaken by a new world
model is planned again before it is sent."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading

import numpy as np
import pytest

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import Cylinder
from protocol.messages import CONTENT_BLOCKED, Collision, State, Task
from protocol.runtime import BusConfig
from protocol.transfer import encode_blocked
from services.planner import overseer
from services.planner.config import PlannerConfig
from tests.planner.rig import TIMEOUT_S, planner_rig

PARK = (0.0, 0.0, 180.0)
GOAL = (120.0, 20.0, 150.0)


def state(mode: str, q: tuple[float, float, float], path_id: int = 0) -> State:
    return State(1.0, q, q, (128, 128, 128), mode, path_id, 0)


async def test_after_a_collision_the_task_is_re_planned_from_where_the_arm_backed_off() -> None:
    cfg = PlannerConfig(bus=BusConfig(transport="memory://recover-test"), go_home=False)
    async with planner_rig("recover-test", cfg) as rig:
        await rig.controller.send("planner", state("idle-task", PARK))
        assert (await rig.answer(Task(5, GOAL))).ok
        first = await rig.next_locus()
        hit = (60.0, 10.0, 165.0)
        await rig.controller.send("planner", state("following", hit, first.path_id))
        await rig.controller.send(
            "planner", Collision("controller", 0, hit, 2.0, "joint 0: 0.10 deg/s")
        )
        await rig.controller.send("planner", state("stopped", hit, first.path_id))
        await rig.controller.send("planner", state("backing-off", hit))
        backed = (55.0, 9.0, 166.0)
        await rig.controller.send("planner", state("holding", backed))
        again = await rig.next_locus()
        assert again.task_id == 5 and again.path_id > first.path_id
        assert np.abs(np.subtract(again.moves[0].q_deg, backed)).max() <= 5.0 + 1e-9
        assert np.allclose(again.moves[-1].q_deg, GOAL)
        with contextlib.suppress(TimeoutError):  # and no failure was reported for the task
            async with asyncio.timeout(0.5):
                raise AssertionError(f"unexpected {await rig.next_result()}")


async def test_after_a_stop_for_its_link_the_controller_holds_and_the_task_is_re_planned() -> None:
    """Repeated drive-watchdog trips or a G64 outage stop the arm; once the link is healthy
    the controller holds where the arm is, and the planner goes on with the task from there."""
    cfg = PlannerConfig(bus=BusConfig(transport="memory://link-stop-test"), go_home=False)
    async with planner_rig("link-stop-test", cfg) as rig:
        await rig.controller.send("planner", state("idle-task", PARK))
        assert (await rig.answer(Task(4, GOAL))).ok
        first = await rig.next_locus()
        here = (70.0, 12.0, 160.0)
        await rig.controller.send("planner", state("following", here, first.path_id))
        await rig.controller.send("planner", state("stopped", here, first.path_id))
        await rig.controller.send("planner", state("holding", here, first.path_id))
        again = await rig.next_locus()
        assert again.task_id == 4 and again.path_id > first.path_id
        assert np.abs(np.subtract(again.moves[0].q_deg, here)).max() <= 5.0 + 1e-9
        assert np.allclose(again.moves[-1].q_deg, GOAL)


async def test_a_collision_the_controller_does_not_recover_from_fails_the_task() -> None:
    cfg = PlannerConfig(
        bus=BusConfig(transport="memory://no-recover-test"), go_home=False, recovery_timeout_s=0.3
    )
    async with planner_rig("no-recover-test", cfg) as rig:
        await rig.controller.send("planner", state("idle-task", PARK))
        assert (await rig.answer(Task(6, GOAL))).ok
        first = await rig.next_locus()
        hit = (60.0, 10.0, 165.0)
        await rig.controller.send("planner", Collision("controller", 0, hit, 2.0, "jammed"))
        await rig.controller.send("planner", state("stopped", hit, first.path_id))
        failed = await rig.next_result()
        assert failed.task_id == 6 and not failed.ok
        assert "collision" in failed.reason and "jammed" in failed.reason
        # the task is over: the controller holding later brings no locus
        await rig.controller.send("planner", state("holding", hit))
        assert (await rig.answer(Task(7, PARK))).ok  # and the next task is planned as usual
        assert (await rig.next_locus()).task_id == 7


async def test_a_plan_overtaken_by_a_new_world_model_is_planned_again_before_it_is_sent(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The can's world model arrives while the task is being planned in the empty one: one
    locus is sent, planned in the can's world."""
    cfg = PlannerConfig(bus=BusConfig(transport="memory://stale-test"), go_home=False)
    grid = JointGrid(cfg.step_deg)
    can = blocked_units([Cylinder((0.0, 310.0), 66.0, float("inf"))], grid)
    planning, applied = threading.Event(), threading.Event()
    worlds: list[int] = []

    class GatedPlanner(overseer.TaskPlanner):
        def plan(self, task: Task, start: object) -> overseer.TaskPlan:  # type: ignore[override]
            worlds.append(self.world.version)
            if len(worlds) == 1:
                planning.set()
                assert applied.wait(TIMEOUT_S), "the can's world never came"
            return super().plan(task, start)  # type: ignore[arg-type]

    apply = overseer.Overseer._apply_transfer

    async def apply_then_open(self: overseer.Overseer, body: bytes) -> None:
        await apply(self, body)
        if self.world.dynamic_blocked.any():
            applied.set()

    monkeypatch.setattr(overseer, "TaskPlanner", GatedPlanner)
    monkeypatch.setattr(overseer.Overseer, "_apply_transfer", apply_then_open)
    caplog.set_level(logging.INFO, logger="services.planner.overseer")
    async with planner_rig("stale-test", cfg) as rig:
        await rig.controller.send("planner", state("idle-task", PARK))
        await rig.operator.send("planner", Task(8, GOAL))
        assert await asyncio.to_thread(planning.wait, TIMEOUT_S)
        await rig.vision.send_transfer(
            "planner", CONTENT_BLOCKED, encode_blocked(grid.step_deg, can)
        )
        locus = await rig.next_locus()
        assert (await rig.next_result()).ok
        assert len(worlds) == 2 and worlds[1] > worlds[0]
        assert "came while planning" in caplog.text
        q = np.array([m.q_deg for m in locus.moves])
        nodes = grid.nearest(q)
        assert not can[nodes[:, 0], nodes[:, 1], nodes[:, 2]].any()
        with contextlib.suppress(TimeoutError):  # the stale plan was never sent
            async with asyncio.timeout(0.5):
                raise AssertionError(f"a second locus {(await rig.next_locus()).path_id}")
