"""The live console of `workcell up`: one readable line per event, a status line now and then.

Every protocol message of the cell is decoded and printed, except the high-rate streams
(camera frames, motor currents, G64 bus cycles, transfer chunks, controller STATE, and the
VIA-POINT / NEW-DEMAND markers of every move), which are summarised: STATE prints only when
the controller's mode or path changes, the streams as rates in the periodic status line
(`markers=True`, as `workcell up -v` sets, prints the markers one by one).  Daemon output
lines are printed with the daemon's name, so one terminal shows the whole cell; a line a
daemon repeats word for word is printed once, then counted ("repeated N times").
"""

from __future__ import annotations

import dataclasses
import enum
import re
import sys
import time
from collections.abc import Iterable
from typing import Any, TextIO

from protocol.codes import Code
from protocol.keys import Key
from protocol.messages import Message, State

SUMMARISED: frozenset[Code] = frozenset(
    {
        Code.FRAME,
        Code.MOTOR_CURRENTS,
        Code.G64_REQUEST,
        Code.G64_REPLY,
        Code.BLOCKED,
        Code.TRAJECTORY,
    }
)
"""Counted, not printed one by one."""

MARKERS: frozenset[Code] = frozenset({Code.VIA_POINT, Code.NEW_DEMAND})
"""Two per move: counted unless the console shows markers."""

_LOG_STAMP = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} ")
"""The asctime a daemon's log line starts with (ignored when spotting a repeated line)."""


def _value(value: Any) -> str:
    """A compact rendering of one payload field."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, enum.IntFlag):
        return str(value.name or int(value))
    if isinstance(value, float):
        return f"{value:.3f}"
    if isinstance(value, bytes):
        return f"<{len(value)} B>"
    if isinstance(value, tuple):
        if len(value) > 6:
            return f"[{len(value)} items]"
        return "(" + ", ".join(_value(v) for v in value) + ")"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}={_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def describe(key: Key, msg: Message) -> str:
    """One line for one message: `sender → recipient  message  field=value ...`."""
    fields = " ".join(
        f"{f.name}={_value(getattr(msg, f.name))}"
        for f in dataclasses.fields(msg)  # type: ignore[arg-type]
    )
    return f"{key.sender:>10} → {key.recipient:<10} {key.code.value:<19} {fields}"


class Console:
    """Prints lines with a wall-clock stamp; counts what it does not print.

    Args:
        out: where to print (stdout by default).
        status_period_s: how often the cell prints a status line.
        markers: print VIA-POINT / NEW-DEMAND one by one (default: counted).
    """

    def __init__(
        self, out: TextIO | None = None, *, status_period_s: float = 5.0, markers: bool = False
    ) -> None:
        self._out = out or sys.stdout
        self.status_period_s = status_period_s
        self._summarised_codes = SUMMARISED if markers else SUMMARISED | MARKERS
        self.summarised: dict[str, int] = {}
        self._last_state: tuple[str, int] | None = None
        self._last_status_t = time.monotonic()
        self._summarised_at_status: dict[str, int] = {}
        self._last_line: dict[str, str] = {}
        self._repeats: dict[str, int] = {}

    def _print(self, source: str, text: str) -> None:
        t = time.time()  # one reading: the stamp's seconds and milliseconds agree
        stamp = time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t * 1e3) % 1000:03d}"
        print(f"{stamp} {source:<10} {text}", file=self._out, flush=True)

    def _flush_repeats(self, source: str) -> None:
        count = self._repeats.pop(source, 0)
        if count:
            self._print(source, f"(the line above repeated {count} more times)")

    def line(self, source: str, text: str) -> None:
        """Print one line under `source` (a daemon's name, "cell", "bus"); a repeat of the
        source's previous line is counted instead."""
        bare = _LOG_STAMP.sub("", text)
        if self._last_line.get(source) == bare:
            self._repeats[source] = self._repeats.get(source, 0) + 1
            return
        self._flush_repeats(source)
        self._last_line[source] = bare
        self._print(source, text)

    def event(self, key: Key, msg: Message) -> None:
        """Show one protocol message (or count it, for the summarised streams)."""
        if key.code in self._summarised_codes:
            name = key.code.value
            self.summarised[name] = self.summarised.get(name, 0) + 1
            return
        if isinstance(msg, State):
            now = (msg.mode, msg.path_id)
            if now == self._last_state:
                self.summarised["state"] = self.summarised.get("state", 0) + 1
                return
            self._last_state = now
        self.line("bus", describe(key, msg))

    def status(self, alive: Iterable[str], extra: str = "") -> None:
        """Print which daemons are up and the rates of the summarised streams."""
        for source in list(self._repeats):
            self._flush_repeats(source)
        now = time.monotonic()
        period_s = max(now - self._last_status_t, 1e-9)
        fresh = {
            n: c - self._summarised_at_status.get(n, 0) for n, c in sorted(self.summarised.items())
        }
        rates = ", ".join(
            f"{name} {count / period_s:.3g}/s" for name, count in fresh.items() if count
        )
        self._summarised_at_status = dict(self.summarised)
        self._last_status_t = now
        up = " ".join(sorted(alive)) or "none"
        self.line("cell", f"up: {up} | {rates or 'no traffic'}{' | ' + extra if extra else ''}")
