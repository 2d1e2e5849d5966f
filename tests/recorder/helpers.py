"""Shared by the recorder tests: a guarded router, the recorder in-process, a planner."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import HalfSpace
from protocol.acl import ROLES, router_options
from protocol.bus import Bus
from protocol.credentials import ensure_users, users_file
from protocol.runtime import BusConfig, open_bus
from protocol.transport.zenoh import ZenohTransport
from services.planner.config import PlannerConfig
from services.planner.overseer import Overseer
from services.planner.world import WorldModel
from services.recorder.record import (
    RecordingSink,
    record_liveliness,
    record_traffic,
    recording,
)
from tests.waiting import wait_until

GRID = JointGrid(5.0)
TIMEOUT_S = 30.0
STATIC = blocked_units([HalfSpace()], GRID)
"""The planner's static environment: the bench top."""


@asynccontextmanager
async def guarded_router(port: int, cell: str) -> AsyncIterator[BusConfig]:
    """The cell's router with access control on, the cell's users made (or kept) in its
    users file; yields the bus config its parties use."""
    ensure_users(users_file(cell), cell, ROLES)
    options = router_options([cell], str(users_file(cell)))
    async with ZenohTransport("router", listen=[f"tcp/127.0.0.1:{port}"], options=options):
        yield BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), cell=cell)


async def until(condition: Callable[[], bool], what: str) -> None:
    """Wait for `condition` (a counter another task or thread updates), or fail."""
    await wait_until(condition, TIMEOUT_S, what=what)


@asynccontextmanager
async def recorder(config: BusConfig, path: Path) -> AsyncIterator[RecordingSink]:
    """`workcell record`'s tasks in this process, as the observer; finished on exit."""
    async with (
        open_bus(config.as_observer(), "operator") as bus,
        recording(path, config.cell) as sink,
        asyncio.TaskGroup() as tg,
    ):
        traffic = tg.create_task(record_traffic(bus, sink), name="test.record")
        alive = tg.create_task(record_liveliness(bus, sink), name="test.alive")
        try:
            yield sink
        finally:
            traffic.cancel()
            alive.cancel()


def start_planner(
    cfg: PlannerConfig, bus: Bus, tg: asyncio.TaskGroup
) -> tuple[Overseer, list[asyncio.Task[None]]]:
    """The planner daemon's inbox loops and re-planning on `bus`, as tasks of `tg` (no
    liveliness loops: the test's vision announces none)."""
    overseer = Overseer(cfg, bus, WorldModel.static_only(GRID, STATIC))
    loops = {
        "vision": overseer.run_vision(),
        "tasks": overseer.run_tasks(),
        "controller": overseer.run_controller(),
        "planning": overseer.run_planning(),
    }
    tasks = [tg.create_task(loop, name=f"test.planner.{name}") for name, loop in loops.items()]
    announce = bus.announce_when_subscribed(len(loops) - 1)  # as the daemon: once it hears
    tasks.append(tg.create_task(announce, name="test.planner.announce"))
    return overseer, tasks


async def planner_up(config: BusConfig) -> None:
    """Return once the planner's token is there: it has subscribed (`start_planner`).  A
    subscriber's matching status would not do: the recorder matches every key."""
    async with (
        open_bus(config.as_observer(), "operator") as observer,
        observer.watch_alive("planner") as changes,
        asyncio.timeout(TIMEOUT_S),
    ):
        async for up in changes:
            if up:
                return
