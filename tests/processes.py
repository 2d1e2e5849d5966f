"""`workcell COMMAND` as a subprocess for integration tests: stderr to a log, killed on exit."""

from __future__ import annotations

import asyncio
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@asynccontextmanager
async def workcell_process(
    command: str, args: list[str], log_path: Path
) -> AsyncIterator[asyncio.subprocess.Process]:
    """`workcell COMMAND ARGS` (stdout piped, stderr to `log_path`); killed if still running."""
    with log_path.open("wb") as log_file:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "services.cli",
            command,
            *args,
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
