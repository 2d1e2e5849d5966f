"""Overseer over a memory bus: a repeated task (markers, §7.3 LUT changes, the next
repetition), world continuity (no task without a world from vision), the controller's return."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import HalfSpace
from cell.robot import PARK_DEG
from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import (
    CONTENT_BLOCKED,
    LutChange,
    MotorCurrents,
    MoveFlags,
    NewDemand,
    State,
    Task,
    TaskResult,
    ViaPoint,
    WorldRequest,
)
from protocol.runtime import BusConfig
from protocol.transport.memory import MemoryTransport
from services.planner import app
from services.planner.config import PlannerConfig
from services.planner.overseer import HOME_TASK_ID, NO_WORLD_YET, VISION_LOST, Overseer
from services.planner.world import WorldModel
from tests.planner.rig import planner_rig
from tests.waiting import wait_until

TIMEOUT_S = 10.0
RATE_HZ = 200.0


def currents_with_transient(t0: float, joint: int, delta_a: float) -> MotorCurrents:
    """0.2 s of currents with one ramp of `delta_a` on `joint` 50 ms in."""
    x = np.full((40, 3), 0.3)
    x[10:18, joint] += np.linspace(0, delta_a, 8)
    x[18:, joint] += delta_a
    return MotorCurrents(t0, RATE_HZ, tuple(tuple(float(v) for v in row) for row in x))


async def test_repeated_task_learns_lut_changes(overseers: list[Overseer]) -> None:
    cfg = PlannerConfig(bus=BusConfig(transport="memory://overseer-test"))
    async with (
        planner_rig("overseer-test", cfg) as rig,
        rig.controller.subscribe(Code.LUT_CHANGE, sender="planner") as luts,
    ):
        (overseer,) = overseers
        park = (0.0, 0.0, 180.0)
        await rig.controller.send("planner", State(0.0, park, park, (0, 0, 0), "idle-task", 0, 0))
        await wait_until(lambda: overseer.current_deg == park, what="the planner has the STATE")
        goal, via = (90.0, 20.0, 150.0), (45.0, 10.0, 160.0)
        result = await rig.answer(Task(9, goal, park, (via,), (False, True), repeat=2))
        assert result.ok, result
        first = await rig.next_locus()
        via_move = next(i for i, m in enumerate(first.moves) if np.allclose(m.q_deg, via))
        assert first.moves[via_move].flags == MoveFlags.NONE  # non-vital, optimum table so far
        last = len(first.moves) - 1

        # Repetition 1: the elbow starts positive in both task moves → an irrelevant stop.
        for move, t in ((0, 1.0), (via_move + 1, 2.0)):
            demand = NewDemand(
                first.path_id, move, first.moves[move].flags, first.moves[move].q_deg, t
            )
            await rig.controller.send("planner", demand)
            # the currents come on another session: send them once the demand is in
            await wait_until(lambda m=move: overseer._demand == (first.path_id, m), what="demand")
            await rig.sim.send("planner", currents_with_transient(t, 2, 1.6))
            await wait_until(
                lambda n=overseer.detector.counts["transient"]: (
                    overseer.detector.counts["transient"] > n
                ),
                what="the transient",
            )
        await rig.controller.send(
            "planner", ViaPoint(first.path_id, last, MoveFlags.VITAL, goal, 3.0)
        )

        second = await rig.next_locus()
        assert second.path_id > first.path_id and second.task_id == 9
        async with asyncio.timeout(TIMEOUT_S):
            change = (await anext(luts)).message
        assert isinstance(change, LutChange)
        assert change.joint == 2 and change.flags == MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT
        assert change.creep > 0
        via_move_2 = next(i for i, m in enumerate(second.moves) if np.allclose(m.q_deg, via))
        assert change.move == via_move_2
        assert second.moves[via_move_2].flags == MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT
        assert np.allclose(second.moves[-1].q_deg, goal)

        # Repetition 2 ends: the task is done; the planner sends the way home (task 0)
        done = ViaPoint(second.path_id, len(second.moves) - 1, MoveFlags.VITAL, goal, 9.0)
        await rig.controller.send("planner", done)
        home = await rig.next_locus()
        assert home.task_id == HOME_TASK_ID and home.path_id > second.path_id
        assert np.allclose(home.moves[0].q_deg, goal, atol=5.0)
        assert np.allclose(home.moves[-1].q_deg, PlannerConfig().home_deg)
        # ... and once the arm is home, nothing more
        at_home = ViaPoint(home.path_id, len(home.moves) - 1, MoveFlags.VITAL, PARK_DEG, 12.0)
        await rig.controller.send("planner", at_home)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.5):  # the time is what is tested: no locus comes
                raise AssertionError(f"unexpected locus {(await rig.next_locus()).path_id}")


async def test_no_task_without_a_world_from_vision_and_the_world_is_asked_for() -> None:
    """A planner that has heard no world from vision refuses a task with the reason; it asks
    vision (WORLD-REQUEST) once vision is there, plans once the world comes, and refuses
    again once vision goes (its puts may be lost from then on) until it re-sends."""
    grid = JointGrid(5.0)
    world = WorldModel.static_only(grid, blocked_units([HalfSpace()], grid))
    cfg = PlannerConfig(bus=BusConfig(transport="memory://world-test"), world_request_s=0.2)
    daemon = asyncio.create_task(app.run(cfg, world), name="test.planner")
    hub = MemoryTransport("world-test")
    try:
        async with hub:
            controller, operator, vision = (
                Bus(hub, party=p) for p in ("controller", "operator", "vision")
            )
            async with (
                operator.subscribe(Code.TASK_RESULT, sender="planner") as results,
                vision.subscribe(Code.WORLD_REQUEST, sender="planner") as requests,
            ):

                async def answer(task_id: int) -> TaskResult:
                    await operator.send("planner", Task(task_id, (90.0, 20.0, 150.0)))
                    async with asyncio.timeout(TIMEOUT_S):
                        while True:
                            result = (await anext(results)).message
                            if isinstance(result, TaskResult) and result.task_id == task_id:
                                return result

                await controller.wait_matched("planner", Code.STATE, TIMEOUT_S)
                await operator.wait_matched("planner", Code.TASK, TIMEOUT_S)
                park = (0.0, 0.0, 180.0)
                await controller.send(
                    "planner", State(0.0, park, park, (0, 0, 0), "idle-task", 0, 0)
                )
                refused = await answer(1)
                assert not refused.ok and refused.reason.startswith(NO_WORLD_YET)

                async with vision.announce():  # vision appears: the planner asks for the world
                    async with asyncio.timeout(TIMEOUT_S):
                        request = (await anext(requests)).message
                    assert isinstance(request, WorldRequest) and request.reason == NO_WORLD_YET
                    async with asyncio.timeout(TIMEOUT_S):  # ... and asks again while unanswered
                        assert isinstance((await anext(requests)).message, WorldRequest)
                    await vision.send_transfer("planner", CONTENT_BLOCKED, b"")
                    accepted = await answer(2)
                    assert accepted.ok, accepted.reason
                # vision has gone: its world may be out of date
                refused = await answer(3)
                assert not refused.ok and refused.reason.startswith(VISION_LOST)
                async with vision.announce():
                    async with asyncio.timeout(TIMEOUT_S):
                        while (await anext(requests)).message != WorldRequest(VISION_LOST):
                            pass
                    await vision.send_transfer("planner", CONTENT_BLOCKED, b"")
                    assert (await answer(4)).ok
    finally:
        daemon.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await daemon


async def test_the_active_task_is_re_planned_when_the_controller_comes_back() -> None:
    """The controller's token goes (a crash, a router outage): it holds or stops and waits
    for a new locus, and nobody knows where the arm is.  Tasks are refused meanwhile; at
    its first STATE back (not calibrating) the active task is re-planned from there."""
    cfg = PlannerConfig(bus=BusConfig(transport="memory://resync-test"), go_home=False)
    async with planner_rig("resync-test", cfg, controller_alive=False) as rig:
        park, goal = (0.0, 0.0, 180.0), (90.0, 20.0, 150.0)
        async with rig.controller.announce():
            await rig.controller.send(
                "planner", State(0.0, park, park, (0, 0, 0), "idle-task", 0, 0)
            )
            assert (await rig.answer(Task(7, goal))).ok
            first = await rig.next_locus()
        # the controller is gone: where the arm is, nobody knows
        refused = await rig.answer(Task(8, goal))
        assert not refused.ok and "configuration is unknown" in refused.reason
        here = (40.0, 10.0, 165.0)
        async with rig.controller.announce():
            calibrating = State(1.0, here, here, (0, 0, 0), "calibrating", 0, 0)
            await rig.controller.send("planner", calibrating)
            held = State(2.0, here, here, (128, 128, 128), "holding", first.path_id, 3)
            await rig.controller.send("planner", held)
            again = await rig.next_locus()
        assert again.task_id == 7 and again.path_id > first.path_id
        assert np.allclose(again.moves[-1].q_deg, goal)
        assert np.abs(np.subtract(again.moves[0].q_deg, here)).max() <= 5.0 + 1e-9
