"""A planner daemon on a memory bus, with the controller, operator and vision as test parties."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import HalfSpace
from protocol.bus import Bus, Envelope
from protocol.codes import Code
from protocol.messages import CONTENT_BLOCKED, CONTENT_TRAJECTORY, Task, TaskResult
from protocol.transfer import Locus, TransferReceiver, decode_locus
from protocol.transport.memory import MemoryTransport
from services.planner import app
from services.planner.config import PlannerConfig
from services.planner.world import WorldModel

TIMEOUT_S = 10.0


@dataclass
class PlannerRig:
    """The planner under test and the parties that talk to it."""

    controller: Bus
    operator: Bus
    vision: Bus
    sim: Bus
    loci: AsyncIterator[Envelope]
    results: AsyncIterator[Envelope]
    receiver: TransferReceiver

    async def next_locus(self) -> Locus:
        """The next complete locus the planner sends the controller."""
        async with asyncio.timeout(TIMEOUT_S):
            async for env in self.loci:
                body = self.receiver.offer(env.message)
                if body is not None:
                    return decode_locus(body)
        raise AssertionError("no locus")

    async def next_result(self) -> TaskResult:
        """The next TASK-RESULT to the operator."""
        async with asyncio.timeout(TIMEOUT_S):
            result = (await anext(self.results)).message
        assert isinstance(result, TaskResult)
        return result

    async def answer(self, task: Task) -> TaskResult:
        """Send a task; its TASK-RESULT."""
        await self.operator.send("planner", task)
        result = await self.next_result()
        assert result.task_id == task.task_id
        return result


@contextlib.asynccontextmanager
async def planner_rig(
    name: str, cfg: PlannerConfig, controller_alive: bool = True
) -> AsyncIterator[PlannerRig]:
    """The planner daemon (`cfg.bus` must name memory transport `name`) over the bench's world,
    vision's all-clear world already sent, the controller announced (unless not
    `controller_alive`: the test holds its token itself)."""
    grid = JointGrid(cfg.step_deg)
    world = WorldModel.static_only(grid, blocked_units([HalfSpace()], grid))
    daemon = asyncio.create_task(app.run(cfg, world), name="test.planner")
    hub = MemoryTransport(name)
    try:
        async with hub:
            controller, operator, vision, sim = (
                Bus(hub, party=p) for p in ("controller", "operator", "vision", "sim")
            )
            async with (
                controller.subscribe(
                    Code.START_OF_FILE, Code.TRAJECTORY, Code.END_OF_FILE, sender="planner"
                ) as loci,
                operator.subscribe(Code.TASK_RESULT, sender="planner") as results,
                controller.announce() if controller_alive else contextlib.nullcontext(),
            ):
                await controller.wait_matched("planner", Code.STATE, TIMEOUT_S)
                await vision.wait_matched("planner", Code.START_OF_FILE, TIMEOUT_S)
                await vision.send_transfer("planner", CONTENT_BLOCKED, b"")
                receiver = TransferReceiver(CONTENT_TRAJECTORY)
                yield PlannerRig(controller, operator, vision, sim, loci, results, receiver)
    finally:
        daemon.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await daemon
