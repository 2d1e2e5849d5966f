"""The planner daemon: one TaskGroup around the Overseer's loops (STYLE.md "Async structure")."""

from __future__ import annotations

import asyncio
import logging
import time

from cell.grid import JointGrid
from cell.static_env import static_blocked, static_obstacles
from protocol.runtime import Shutdown, open_bus, wait_for_signals
from services.planner.config import PlannerConfig
from services.planner.overseer import Overseer
from services.planner.world import WorldModel

log = logging.getLogger(__name__)


def static_world(cfg: PlannerConfig) -> WorldModel:
    """The world before vision has spoken: the cached static environment (§6.6)."""
    grid = JointGrid(cfg.step_deg)
    t0 = time.perf_counter()
    units = static_blocked(grid, cfg.robot, cfg.static_file, cfg.cache_dir)
    log.info(
        "static environment: %d BLOCKED units of %d at %g° (%.0f ms)",
        int(units.sum()),
        grid.size,
        grid.step_deg,
        1e3 * (time.perf_counter() - t0),
    )
    return WorldModel.static_only(grid, units, static_obstacles(cfg.static_file), cfg.robot)


async def run(cfg: PlannerConfig, world: WorldModel | None = None) -> None:
    """Run until SIGINT/SIGTERM.

    Args:
        cfg: the configuration (cfg.bus: the bus settings).
        world: a prepared static world (default: built from cfg, off the loop).
    """
    base = world if world is not None else await asyncio.to_thread(static_world, cfg)
    async with open_bus(cfg.bus, "planner") as bus:
        overseer = Overseer(cfg, bus, base)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="planner.signals")
                listeners = (
                    overseer.run_vision(),
                    overseer.run_tasks(),
                    overseer.run_controller(),
                    overseer.run_currents(),
                )
                names = ("vision", "tasks", "controller", "currents")
                for name, loop in zip(names, listeners, strict=True):
                    tg.create_task(loop, name=f"planner.{name}")  # one subscription each
                tg.create_task(overseer.run_planning(), name="planner.planning")
                tg.create_task(overseer.run_vision_alive(), name="planner.vision-alive")
                tg.create_task(overseer.run_world_requests(), name="planner.world-requests")
                tg.create_task(overseer.run_controller_alive(), name="planner.controller-alive")
                tg.create_task(
                    bus.announce_when_subscribed(len(listeners)), name="planner.announce"
                )
                log.info(
                    "planner ready (%s planner, %s metric, %g° grid)",
                    cfg.planner,
                    cfg.metric.value,
                    cfg.step_deg,
                )
        except* Shutdown:
            log.info("planner stopped: %s", overseer.stats)
