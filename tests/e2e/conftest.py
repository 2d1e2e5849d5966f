"""Helpers for the end-to-end tests: the cell on real processes and a real router."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path

from protocol.messages import Message
from services.cellup.runner import Cell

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
