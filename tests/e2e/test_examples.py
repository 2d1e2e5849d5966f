"""The scripts in examples/ (the documented Python API) against a real cell: a task sent and
answered, the arm's STATE followed and vision's worlds watched as the read-only observer."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from services.cellup.runner import Cell, CellOptions
from tests.e2e.conftest import FAST_START, SHORT_DEMO

pytestmark = pytest.mark.slow

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


async def run_example(cell: Cell, script: str, *args: str, timeout_s: float = 60.0) -> str:
    """Run examples/`script` against `cell`; its stdout (it must exit 0)."""
    bus = ["--connect", cell.endpoint, "--cell", cell.options.cell]
    bus += ["--credentials", cell.command.credentials or ""]
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        str(EXAMPLES / script),
        *args,
        *bus,
        stdout=asyncio.subprocess.PIPE,
        stderr=sys.stderr,
    )
    async with asyncio.timeout(timeout_s):
        out, _ = await proc.communicate()
    assert proc.returncode == 0, f"{script} exited {proc.returncode}: {out.decode()}"
    return out.decode()


async def test_the_examples_send_a_task_follow_the_arm_and_watch_the_bench() -> None:
    options = CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="e2e-examples")
    async with Cell(options) as cell:
        watching = asyncio.create_task(run_example(cell, "watch_obstacles.py", "--count", "1"))
        following = await run_example(cell, "follow_arm.py", "--count", "5")
        assert len(following.splitlines()) == 5 and "q = (" in following
        answer = await run_example(cell, "send_task.py", "--goal", "120", "20", "150")
        assert answer.startswith("task 100 accepted"), answer
        world = await watching  # the can put down at 3.3 s, or taken away at 12 s
        assert "world:" in world, world
