"""`workcell COMMAND` as a subprocess for integration tests: stderr to a log, killed on exit.

Started as `workcell up` starts its daemons (`services.cellup.supervisor.guarded`): at the
daemon's priority (`runner.NICENESS`: the controller and the sim above the machine where
allowed) and gone with the test process."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from services.cellup.runner import NICENESS
from services.cellup.supervisor import guarded, workcell_argv

ROOT = Path(__file__).resolve().parents[1]


@asynccontextmanager
async def workcell_process(
    command: str, args: list[str], log_path: Path
) -> AsyncIterator[asyncio.subprocess.Process]:
    """`workcell COMMAND ARGS` (stdout piped, stderr to `log_path`); killed if still running."""
    argv = guarded(workcell_argv([command, *args]), NICENESS.get(command, 0))
    with log_path.open("wb") as log_file:
        proc = await asyncio.create_subprocess_exec(
            *argv,
            stdout=asyncio.subprocess.PIPE,
            stderr=log_file,
            cwd=ROOT,
        )
        try:
            yield proc
        finally:
            if proc.returncode is None:
                proc.kill()
            await proc.wait()
