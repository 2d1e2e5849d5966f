"""`workcell up` as a user runs it: a console, a report, and SIGTERM leaves no process behind."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest

from tests.e2e.conftest import HERE, SHORT_DEMO

pytestmark = [pytest.mark.slow, pytest.mark.timeout(110)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split()[2] != "Z"


class Up:
    """A running `workcell up` and the lines it printed."""

    def __init__(self, process: asyncio.subprocess.Process) -> None:
        self.process = process
        self.lines: list[str] = []
        self.pids: dict[str, int] = {}

    async def read_until(self, text: str, timeout_s: float) -> None:
        """Read the console until a line contains `text`."""
        assert self.process.stdout is not None
        try:
            async with asyncio.timeout(timeout_s):
                async for raw in self.process.stdout:
                    line = raw.decode(errors="replace").rstrip()
                    self.lines.append(line)
                    started = re.search(r"started (\w+) \(pid (\d+)\)", line)
                    if started:
                        self.pids[started.group(1)] = int(started.group(2))
                    if text in line:
                        return
        except TimeoutError:
            raise AssertionError(
                f"no {text!r} in {timeout_s:g} s:\n" + "\n".join(self.lines[-30:])
            ) from None
        raise AssertionError(f"workcell up ended before {text!r}:\n" + "\n".join(self.lines[-30:]))

    async def terminate(self, timeout_s: float = 60) -> tuple[int, str]:
        """SIGTERM, then the exit status and the rest of the output."""
        assert self.process.stdout is not None
        self.process.send_signal(signal.SIGTERM)
        async with asyncio.timeout(timeout_s):
            rest = (await self.process.stdout.read()).decode(errors="replace")
            return await self.process.wait(), rest


@asynccontextmanager
async def workcell_up(*args: str) -> AsyncIterator[Up]:
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "services.cli", "up", "--scenario", str(SHORT_DEMO), *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    up = Up(process)
    try:
        yield up
    finally:
        if process.returncode is None:  # a failed test: the daemons go with it (PDEATHSIG)
            process.kill()
            await process.wait()
        for name, pid in up.pids.items():
            assert not _alive(pid), f"{name} (pid {pid}) survived workcell up"


async def test_up_console_report_and_clean_sigterm(tmp_path: Path) -> None:
    report_path, plot_path = tmp_path / "report.json", tmp_path / "trace.png"
    args = (
        "--no-calibrate",
        "--report",
        str(report_path),
        "--plot",
        str(plot_path),
        "--cell",
        "e2e-up",
    )
    async with workcell_up(*args) as up:
        await up.read_until("new trajectory locus", 60)
        assert {"router", "sim", "vision", "planner", "controller"} <= set(up.pids)
        console = "\n".join(up.lines)
        for expected in ("sim is UP", "vision is UP", "planner is UP", "controller is UP",
                         "all daemons up", "operator → planner", "task 1",
                         "access control for cell(s) e2e-up"):  # fmt: skip
            assert expected in console, f"console lacks {expected!r}"
        status, rest = await up.terminate()
        assert status == 0, rest[-3000:]
        assert "stopped: controller=0" in rest, rest[-3000:]
    report = json.loads(report_path.read_text())
    assert {"replans", "moves", "collisions"} <= set(report)
    assert report["collisions"] == []
    assert plot_path.read_bytes().startswith(b"\x89PNG")


async def test_sigterm_while_the_daemons_are_starting() -> None:
    async with workcell_up("--no-calibrate", "--cell", "e2e-up-early") as up:
        await up.read_until("started controller", 60)  # the daemons are not up yet
        status, rest = await up.terminate()
        assert status == 0, rest[-3000:]


async def test_up_exits_non_zero_when_the_sim_recorded_a_collision(tmp_path: Path) -> None:
    """The ram hits the arm every 2.5 s of the scenario: a run of 8 s has a collision."""
    report_path = tmp_path / "report.json"
    ram = HERE / "ram.toml"
    args = (
        "--scenario",
        str(ram),
        "--no-calibrate",
        "--duration",
        "8",
        "--report",
        str(report_path),
    )
    async with workcell_up(*args, "--cell", "e2e-up-ram") as up:
        assert up.process.stdout is not None
        async with asyncio.timeout(90):
            output = (await up.process.stdout.read()).decode(errors="replace")
            status = await up.process.wait()
        up.pids = {m[0]: int(m[1]) for m in re.findall(r"started (\w+) \(pid (\d+)\)", output)}
    assert status == 3, output[-3000:]
    assert "the sim recorded" in output
    collisions = json.loads(report_path.read_text())["collisions"]
    assert collisions and {c["obstacle"] for c in collisions} == {"ram"}
