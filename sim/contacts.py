"""The sim's own contact list: ground truth, never lost with a message (docs/ARCHITECTURE.md §6a).

A contact reaches the operator as a SIM-EVENT, and a put while the router is down is lost
silently.  So `workcell sim --contacts FILE` also appends every contact to FILE as it
begins: one JSON object per line (JSON Lines), flushed to the kernel before the physics
takes another step, so a `kill -9` of the sim loses none and nothing is left to write at
exit (SIGTERM or not).  A record is the SIM-EVENT's detail plus its time `t`:

    {"t": 1797442084.0, "obstacle": "beer-can", "q_deg": [90.0, 20.0, 150.0],
     "depth_mm": 0.4, "t_sim_s": 12.345}

The file is opened for appending: a restarted sim adds to the list of the one before
(whoever passes the path starts it empty).  `read_contacts` reads it back for the
report (`services/cellup`), which adds every contact no SIM-EVENT announced.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

log = logging.getLogger(__name__)


class ContactFile:
    """Appends contact records to a JSON Lines file; use `await ContactFile.open(...)`.

    Args:
        handle: the file, open for appending.
        stamp: simulated time → the wall-clock time the SIM-EVENT carries.
    """

    def __init__(self, handle: IO[str], stamp: Callable[[float], float]) -> None:
        self._handle = handle
        self._stamp = stamp
        self.written = 0

    @classmethod
    async def open(cls, path: Path, stamp: Callable[[float], float]) -> ContactFile:
        """Open (and create) `path` for appending, off the event loop."""
        handle = await asyncio.to_thread(path.open, "a", encoding="utf-8")
        log.info("contacts go to %s as they happen", path)
        return cls(handle, stamp)

    async def append(self, detail: Mapping[str, Any]) -> None:
        """Write one contact (a collision SIM-EVENT's detail) and flush it, off the loop."""
        line = json.dumps({"t": self._stamp(float(detail["t_sim_s"])), **detail})
        await asyncio.to_thread(self._write, line)
        self.written += 1

    def _write(self, line: str) -> None:
        self._handle.write(line + "\n")
        self._handle.flush()

    async def close(self) -> None:
        """Close the file (everything is on disk already)."""
        await asyncio.to_thread(self._handle.close)


def read_contacts(path: Path) -> list[dict[str, Any]]:
    """The records of a contact file, in order; a line that is not a JSON object (a torn
    write, a foreign file) is skipped with a warning.  A missing file has none."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    records = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            log.warning("%s:%d: not a contact record (%s)", path, number, err)
            continue
        if isinstance(record, dict):
            records.append(record)
        else:
            log.warning("%s:%d: not a contact record (a %s)", path, number, type(record).__name__)
    return records
