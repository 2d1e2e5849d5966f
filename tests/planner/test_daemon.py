"""The planner daemon on a real zenoh router: transfers in, TASK → TASK-RESULT, loci out."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import numpy as np
import pytest

from cell.cspace import blocked_units
from cell.grid import JointGrid, segments_clear
from cell.obstacles import HalfSpace, Sphere
from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    EnvironmentChanged,
    MotorCurrents,
    State,
    Stop,
    Task,
    TaskResult,
)
from protocol.runtime import BusConfig
from protocol.transfer import Locus, TransferReceiver, decode_locus, encode_blocked
from protocol.transport.zenoh import ZenohTransport
from services.planner import app
from services.planner.config import PlannerConfig
from services.planner.overseer import Overseer
from services.planner.world import WorldModel
from tests.waiting import wait_until

GRID = JointGrid(5.0)
TIMEOUT_S = 10.0


@pytest.fixture(scope="module")
def static_units() -> np.ndarray:
    return blocked_units([HalfSpace()], GRID)


@contextlib.asynccontextmanager
async def party(port: int, name: str) -> AsyncIterator[Bus]:
    async with ZenohTransport("client", connect=[f"tcp/127.0.0.1:{port}"]) as t:
        yield Bus(t, party=name)


async def next_locus(inbox: AsyncIterator[object], receiver: TransferReceiver) -> Locus:
    async with asyncio.timeout(TIMEOUT_S):
        async for env in inbox:
            body = receiver.offer(env.message)  # type: ignore[attr-defined]
            if body is not None:
                return decode_locus(body)
    raise AssertionError("locus subscription ended")


def locus_path(locus: Locus, start: tuple[float, float, float]) -> np.ndarray:
    return np.vstack([start, [m.q_deg for m in locus.moves]])


async def test_daemon_plans_tasks_and_replans_on_a_new_world(
    tcp_port: int, static_units: np.ndarray, overseers: list[Overseer]
) -> None:
    first = blocked_units([Sphere((0.0, 210.0, 50.0), 0.0)], GRID)  # the §6.6 point object
    second = blocked_units([Sphere((0.0, 300.0, 0.0), 60.0)], GRID)
    cfg = PlannerConfig(bus=BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{tcp_port}",)))
    start = (30.0, 5.0, 100.0)
    async with ZenohTransport("router", listen=[f"tcp/127.0.0.1:{tcp_port}"]):
        daemon = asyncio.create_task(
            app.run(cfg, WorldModel.static_only(GRID, static_units)), name="test.planner"
        )
        try:
            async with (
                party(tcp_port, "vision") as vision,
                party(tcp_port, "controller") as controller,
                party(tcp_port, "operator") as operator,
                party(tcp_port, "sim") as sim,
                controller.subscribe(
                    Code.START_OF_FILE, Code.TRAJECTORY, Code.END_OF_FILE, sender="planner"
                ) as loci,
                controller.subscribe(Code.STOP, sender="planner") as stops,
                operator.subscribe(Code.TASK_RESULT, sender="planner") as results,
            ):
                receiver = TransferReceiver(CONTENT_TRAJECTORY)
                await vision.wait_matched("planner", Code.START_OF_FILE, TIMEOUT_S)
                await operator.wait_matched("planner", Code.TASK, TIMEOUT_S)
                await controller.wait_matched("planner", Code.STATE, TIMEOUT_S)
                await vision.send_transfer(
                    "planner", CONTENT_BLOCKED, encode_blocked(GRID.step_deg, first)
                )
                await controller.send(
                    "planner", State(0.0, start, start, (0, 0, 0), "idle-task", 0, 0)
                )
                # Bad input changes nothing and the daemon goes on: a transfer for another grid.
                await vision.send_transfer(
                    "planner", CONTENT_BLOCKED, encode_blocked(10.0, np.zeros((31, 15, 10), bool))
                )
                # Transfers, STATE and TASK travel on different sessions: the TASK goes once
                # the planner has taken in the world, the bad transfer and the arm's place.
                (overseer,) = overseers
                await wait_until(
                    lambda: (
                        overseer.stats.worlds == 1
                        and overseer.stats.rejected["grid mismatch"] == 1
                        and overseer.current_deg == start
                    ),
                    TIMEOUT_S,
                    what="the planner has its world and the arm's state",
                )

                await operator.send("planner", Task(41, (140.0, 5.0, 105.0)))
                async with asyncio.timeout(TIMEOUT_S):
                    result = (await anext(results)).message
                assert isinstance(result, TaskResult) and result.task_id == 41 and result.ok, result
                path = np.array(result.path_deg)
                assert np.allclose(path[0], start) and np.allclose(path[-1], (140, 5, 105))
                assert segments_clear(first, GRID, path[:-1], path[1:]).all()
                assert not segments_clear(first, GRID, [start], [(140, 5, 105)])[
                    0
                ]  # a detour was needed

                locus = await next_locus(loci, receiver)
                assert locus.task_id == 41 and np.allclose(locus.moves[-1].q_deg, (140, 5, 105))
                moved = locus_path(locus, start)
                assert np.abs(np.diff(moved, axis=0)).max() <= cfg.intermediate_step_deg + 1e-9
                assert segments_clear(first | static_units, GRID, moved[:-1], moved[1:]).all()

                # The environment changes: vision says so, then sends the new world model.
                await vision.send("planner", EnvironmentChanged(1, "moved", 0.0))
                await vision.send_transfer(
                    "planner", CONTENT_BLOCKED, encode_blocked(GRID.step_deg, second)
                )
                # The re-plan waits for the new world: its very first locus avoids the new obstacle.
                replanned = await next_locus(loci, receiver)
                moved = locus_path(replanned, start)
                assert segments_clear(second, GRID, moved[:-1], moved[1:]).all()
                assert not segments_clear(
                    second, GRID, locus_path(locus, start)[:-1], locus_path(locus, start)[1:]
                ).all()
                assert replanned.path_id > locus.path_id and replanned.task_id == 41

                # An unreachable GOAL is refused with the reason, and the daemon keeps running.
                await operator.send("planner", Task(42, (0.0, -30.0, 90.0)))
                async with asyncio.timeout(TIMEOUT_S):
                    refused = (await anext(results)).message
                assert (
                    isinstance(refused, TaskResult)
                    and not refused.ok
                    and "collides" in refused.reason
                )

                # A jammed joint: the Peak Detector sees the current level and sends STOP.
                await sim.wait_matched("planner", Code.MOTOR_CURRENTS, TIMEOUT_S)
                samples = tuple((0.3, 2.9 if 50 <= i < 350 else 0.3, 0.3) for i in range(400))
                await sim.send("planner", MotorCurrents(100.0, 1000.0, samples))
                async with asyncio.timeout(TIMEOUT_S):
                    stop = (await anext(stops)).message
                assert isinstance(stop, Stop) and "level" in stop.reason
            assert not daemon.done()
        finally:
            daemon.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await daemon
