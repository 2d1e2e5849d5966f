"""`workcell up` as a user runs it: a console, a report, and SIGTERM leaves no process behind."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import sys
from pathlib import Path

import pytest

from tests.e2e.conftest import SHORT_DEMO

pytestmark = [pytest.mark.slow, pytest.mark.timeout(110)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split()[2] != "Z"


async def test_up_console_report_and_clean_sigterm(tmp_path: Path) -> None:
    report_path, plot_path = tmp_path / "report.json", tmp_path / "trace.png"
    up = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "services.cli",
        "up",
        "--scenario",
        str(SHORT_DEMO),
        "--no-calibrate",
        "--report",
        str(report_path),
        "--plot",
        str(plot_path),
        "--cell",
        "e2e-up",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
        start_new_session=True,
    )
    assert up.stdout is not None
    lines: list[str] = []
    pids: dict[str, int] = {}
    async with asyncio.timeout(60):
        async for raw in up.stdout:
            line = raw.decode(errors="replace").rstrip()
            lines.append(line)
            started = re.search(r"started (\w+) \(pid (\d+)\)", line)
            if started:
                pids[started.group(1)] = int(started.group(2))
            if "new trajectory locus" in line:
                break
    assert {"router", "sim", "vision", "planner", "controller"} <= set(pids), lines[-20:]
    console = "\n".join(lines)
    for expected in (
        "sim is UP",
        "vision is UP",
        "planner is UP",
        "controller is UP",
        "all daemons up",
        "operator → planner",
        "task",
    ):
        assert expected in console, f"console lacks {expected!r}"
    up.send_signal(signal.SIGTERM)
    async with asyncio.timeout(60):
        rest = (await up.stdout.read()).decode(errors="replace")
        assert await up.wait() == 0, rest[-3000:]
    assert "stopped: controller=0" in rest, rest[-3000:]
    for name, pid in pids.items():
        assert not _alive(pid), f"{name} (pid {pid}) survived workcell up"
    report = json.loads(report_path.read_text())
    assert {"replans", "moves", "collisions"} <= set(report)
    assert report["collisions"] == []
    assert plot_path.read_bytes().startswith(b"\x89PNG")
