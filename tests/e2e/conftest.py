"""Helpers for the end-to-end tests: the cell on real processes and a real router."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cell.collision import clearance_mm
from cell.obstacles import Obstacle
from protocol.messages import Message
from services.cellup.runner import Cell
from sim.truth import PHYSICAL_MODEL

HERE = Path(__file__).resolve().parent
FAST_START = {"controller": ["--no-calibrate"]}
"""The short demo's encoders read 0 at 0°, so the controller may skip its ~18 s calibration."""
SHORT_DEMO = Path(__file__).resolve().parents[2] / "services" / "cellup" / "short_demo.toml"


async def next_message(
    queue: asyncio.Queue[Message], predicate: Callable[[Message], bool], timeout_s: float, what: str
) -> Message:
    """The next queued message that satisfies `predicate`; fails the test after `timeout_s`."""
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                msg = await queue.get()
                if predicate(msg):
                    return msg
    except TimeoutError:
        raise AssertionError(f"no {what} within {timeout_s:g} s") from None


async def until(cell: Cell, check: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Wait until `check()` holds, re-checking on every message the cell observes."""
    try:
        await cell.wait_until(check, timeout_s)
    except TimeoutError:
        raise AssertionError(f"{what}: not within {timeout_s:g} s") from None


def path_clearance_mm(
    path_deg: tuple[tuple[float, float, float], ...], obstacles: list[Obstacle]
) -> float:
    """Smallest gap between the physical arm (the sim's truth model) and `obstacles` along the
    straight joint-space segments of a path, mm."""
    path = np.asarray(path_deg, dtype=np.float64)
    t = np.linspace(0.0, 1.0, 50)[:, None, None]
    samples = (path[:-1][None] + t * (path[1:] - path[:-1])[None]).reshape(-1, 3)
    return float(clearance_mm(samples, obstacles, PHYSICAL_MODEL).min())
