"""The whole cell on real processes and a real router: the §6.6 demonstration and its failures.

Each test starts `workcell router` and the four daemons as separate processes (the argv
from services/cellup/commands.py), watches the protocol traffic as the operator, and
judges the run on the sim's ground truth (SIM-EVENT collisions) and the controller's
own markers (STATE, VIA-POINT, NEW-DEMAND).
"""

from __future__ import annotations

import asyncio
import dataclasses
import signal
from pathlib import Path

import numpy as np
import pytest

from cell.obstacles import Cylinder
from protocol.codes import Code
from protocol.errors import TransportError
from protocol.messages import Message, State, TaskResult
from protocol.transport.zenoh import ZenohTransport
from services.cellup.commands import DAEMONS, daemon_argv
from services.cellup.runner import STATE_KEY, WORLD_KEY, Cell, CellOptions
from services.cellup.supervisor import workcell_argv
from services.controller.config import IdleConfig
from sim.scenario import load_scenario
from tests.e2e.conftest import (
    FAST_START,
    HERE,
    SHORT_DEMO,
    next_message,
    path_clearance_mm,
    until,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(110)]

"""The arm itself: the default model less its 10 mm safety margin (§3.6), as the sim's truth."""
CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="beer-can")
TASKS = load_scenario(SHORT_DEMO).task_messages


def replanned(cell: Cell, reason: str) -> bool:
    return any(r.reason == reason and r.latency_ms is not None for r in cell.recorder.replans)


def goal_reached(cell: Cell) -> bool:
    return any(m.goal_reached for m in cell.recorder.moves.values())


async def run_demonstration(cell: Cell) -> dict[str, object]:
    """Tasks in, obstacle in, re-plan, obstacle out, all-clear and re-plan, goal reached."""
    async with asyncio.TaskGroup() as tg:
        tg.create_task(cell.run_tasks(TASKS), name="test.tasks")
        await until(
            cell, lambda: replanned(cell, "appeared"), 20, "a re-plan after the beer can appeared"
        )
        await until(
            cell,
            lambda: replanned(cell, "removed") and bool(cell.recorder.all_clear_t),
            25,
            "all-clear and a re-plan after the beer can was removed",
        )
        try:
            await until(cell, lambda: goal_reached(cell), 25, "the goal reached")
        except AssertionError as err:
            last = [(m["path_id"], m["last_error_deg"]) for m in cell.report()["moves"]]
            raise AssertionError(f"{err}; (path, last error °): {last}") from None
    return cell.report()


def assert_demonstration(report: dict[str, object]) -> None:
    assert report["collisions"] == [], f"the sim recorded collisions: {report['collisions']}"
    replans = report["replans"]
    assert isinstance(replans, list) and replans
    for replan in replans:
        if replan["latency_ms"] is not None:
            assert 0 < replan["latency_ms"] < 5_000, replan
    moves = report["moves"]
    assert isinstance(moves, list) and any(m["goal_reached"] and m["duration_s"] > 0 for m in moves)


async def test_demonstration_replans_around_the_can_and_back(tmp_path: Path) -> None:
    async with Cell(CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="e2e")) as cell:
        for name in DAEMONS:  # the processes run exactly what compose.yaml runs, bar the endpoint
            assert cell.supervisor.children[name].argv == workcell_argv(
                daemon_argv(cell.command, name)
            )
        report = await run_demonstration(cell)
        # where the arm was when it got the task: the start of the first locus
        first_start = next(m.path_deg[0] for m in cell.recorder.history if m.path_deg)
        avoiding = [
            m
            for m in cell.recorder.moves.values()
            if m.path_deg and m.path_id == _path_after(cell, "appeared")
        ]
        direct = [
            m
            for m in cell.recorder.moves.values()
            if m.path_deg and m.path_id == _path_after(cell, "removed")
        ]
    assert_demonstration(report)
    assert report["exits"]["controller"] == [0], "the controller parked and exited cleanly"
    # The path planned with the can on the bench keeps clear of it; the one after the
    # all-clear is direct: straight joint-space legs that turn only at task configurations.
    assert avoiding and direct
    assert path_clearance_mm(avoiding[0].path_deg, [CAN]) > 0
    task = TASKS[0][1]
    task_points = np.array([first_start, *task.via_deg, task.goal_deg])
    for corner in _corners(direct[0].path_deg):
        assert np.abs(task_points - corner).max(axis=1).min() < 1.0, (corner, direct[0].path_deg)


def _path_after(cell: Cell, reason: str) -> int | None:
    for replan in cell.recorder.replans:
        if replan.reason == reason:
            return replan.new_path_id
    return None


def _corners(path_deg: tuple[tuple[float, float, float], ...]) -> np.ndarray:
    """Interior points of a path where its direction in joint space turns by more than 3°."""
    path = np.asarray(path_deg, dtype=np.float64)
    d = np.diff(path, axis=0)
    d = d[np.linalg.norm(d, axis=1) > 1e-6]
    path = path[np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6])]
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    turn = np.degrees(np.arccos(np.clip((u[:-1] * u[1:]).sum(axis=1), -1.0, 1.0)))
    return path[1:-1][turn > 3.0]


async def test_planner_killed_mid_motion_controller_holds_then_recovers() -> None:
    async with Cell(CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="e2e-kill")) as cell:
        async with cell.messages(Code.STATE) as states:
            assert (await cell.request_task(TASKS[0][1])).ok
            await next_message(
                states,
                lambda m: isinstance(m, State) and m.path_id > 0 and m.mode == "following",
                30,
                "the controller following a path",
            )
            cell.kill("planner", signal.SIGKILL, restart=False)  # restarted below, by the test
            await cell.wait_alive(["planner"], 10, up=False)
            held = await next_message(
                states,
                lambda m: isinstance(m, State) and m.mode == "holding",
                15,
                "the controller holding after the planner died",
            )
            assert held.path_id > 0
            # ... at one place while nobody plans: the hold target stays, the arm settles on it.
            for _ in range(10):
                later = await next_message(
                    states, lambda m: isinstance(m, State), 10, "STATE while held"
                )
                assert later.mode == "holding" and later.target_deg == held.target_deg, later
            assert np.abs(np.subtract(later.q_deg, later.target_deg)).max() < 1.0, later
            # Restart only the planner; the cell carries on without restarting anything else.
            worlds = cell.recorder.counts.get(WORLD_KEY, 0)
            await cell.start_daemon("planner")
            await cell.wait_alive(["planner"], 30)
            # It plans only once vision has re-sent the world (it does when the planner is up).
            await until(
                cell,
                lambda: cell.recorder.counts.get(WORLD_KEY, 0) > worlds,
                15,
                "vision's world re-sent to the new planner",
            )
            # The new planner knows the arm only from the controller's next STATEs.
            while not states.empty():
                states.get_nowait()
            for _ in range(2):
                await next_message(
                    states, lambda m: isinstance(m, State), 10, "STATE after the restart"
                )
            sent_before = len(cell.recorder.history)
            result = await cell.request_task(dataclasses.replace(TASKS[0][1], task_id=2))
            assert result.ok, result.reason
            await until(
                cell,
                lambda: (
                    len(cell.recorder.history) > sent_before
                    and cell.recorder.controller_mode == "following"
                ),
                30,
                "the controller following the new planner's path",
            )
            await until(cell, lambda: goal_reached(cell), 25, "the goal reached after the restart")
        for name in ("sim", "vision", "controller"):
            assert len(cell.supervisor.children[name].exits) == 0, f"{name} was restarted or died"
        assert cell.supervisor.children["planner"].restarts == []  # the test restarted it
    assert cell.report()["collisions"] == []


async def test_serial_links_and_g64_over_the_bridge() -> None:
    options = CellOptions(
        scenario=SHORT_DEMO, extra=FAST_START, cell="e2e-serial", serial_links=True, g64_serial=True
    )
    async with Cell(options) as cell:
        assert any("--link" in child.argv for child in cell.supervisor.children.values())
        report = await run_demonstration(cell)
    assert_demonstration(report)


def task_results(queue: asyncio.Queue[Message]) -> list[TaskResult]:
    """Every TASK-RESULT queued so far."""
    drained = [queue.get_nowait() for _ in range(queue.qsize())]
    return [msg for msg in drained if isinstance(msg, TaskResult)]


async def test_two_cells_on_one_router_do_not_hear_each_other() -> None:
    """Cell a runs whole; cell b (its own planner) shares a's router.  Each planner answers
    only the task sent in its own cell, and nothing of one cell shows up in the other.

    Cell a's planner may send further results for its own task 1 (a re-plan that fails
    while the short demo's can stands in the arm's way): the test judges task ids, not
    how many results cell a's own task produced.
    """
    options_a = CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="a", guest_cells=("b",))
    async with Cell(options_a) as a:
        options_b = CellOptions(
            scenario=SHORT_DEMO, cell="b", port=a.port, embedded_router=False, daemons=("planner",)
        )
        async with Cell(options_b) as b:
            # the embedded router is guarded: a session without credentials cannot join
            with pytest.raises(TransportError, match="without credentials"):
                await ZenohTransport("client", connect=[a.endpoint]).open()
            async with (
                a.messages(Code.TASK_RESULT) as a_results,
                b.messages(Code.TASK_RESULT) as b_results,
            ):
                a_task, b_task = TASKS[0][1], dataclasses.replace(TASKS[0][1], task_id=2)
                await a.request_task(a_task)
                # b's planner answers too (it refuses: cell b has no arm, so no STATE)
                await b.request_task(b_task)
                # A window for a stray answer (or anything else) to cross between the cells,
                # counted in cell a's own traffic, which cell b would hear if anything crossed.
                states = a.recorder.counts.get(STATE_KEY, 0)
                await until(
                    a,
                    lambda: a.recorder.counts.get(STATE_KEY, 0) >= states + 40,
                    30,
                    "40 more STATEs in cell a",
                )
                a_seen, b_seen = task_results(a_results), task_results(b_results)
        b_counts = b.report()["message_counts"]
    a_counts = a.report()["message_counts"]
    assert {r.task_id for r in a_seen} == {a_task.task_id}, a_seen
    assert {r.task_id for r in b_seen} == {b_task.task_id}, b_seen
    assert not any(r.ok for r in b_seen), b_seen
    assert a_counts.get("planner>operator:task-result", 0) >= 1
    assert b_counts.get("planner>operator:task-result", 0) >= 1
    assert not any(name.startswith(("sim>", "vision>", "controller>")) for name in b_counts), (
        b_counts
    )


async def test_a_repeated_task_between_two_obstacles_returns_to_the_idle_task() -> None:
    """The cube and the can in view together; the task twice (the second locus starts at
    its goal); then the arm goes back to the idle task along what it followed — never
    straight across the bench, where the can stands (that was a collision once)."""
    scenario = HERE / "two_obstacles_fast.toml"
    async with Cell(CellOptions(scenario=scenario, extra=FAST_START, cell="e2e-two")) as cell:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(cell.run_tasks(load_scenario(scenario).task_messages))
            await until(
                cell,
                lambda: sum(m.goal_reached for m in cell.recorder.moves.values()) >= 2,
                40,
                "both repetitions' goals reached",
            )
            await until(
                cell,
                lambda: (
                    cell.recorder.controller_mode == "idle-task"
                    and cell.recorder.controller_path_id == 0
                ),
                30,
                "the arm back in the idle task",
            )
            back = len(cell.recorder.trace.q_deg)
            # the swing itself: the waist at one of its ends (a via point is passed within 1°)
            ends = IdleConfig().waist_deg
            await until(
                cell,
                lambda: any(
                    min(abs(q[0] - end) for end in ends) < 2.0
                    for q in cell.recorder.trace.q_deg[back:]
                ),
                30,
                "the idle swing at one of its ends",
            )
        report = cell.report()
    assert report["collisions"] == [], report["collisions"]
    assert [r["ok"] for r in report["task_results"]] == [True]
