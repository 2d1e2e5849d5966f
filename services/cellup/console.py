"""The live console of `workcell up`: one readable line per event, a status line now and then.

Every protocol message of the cell is decoded and printed, except the high-rate streams
(camera frames, motor currents, G64 bus cycles, transfer chunks, controller STATE), which
are summarised: STATE prints only when the controller's mode or path changes, the streams
as rates in the periodic status line.  Daemon output lines are printed with the daemon's
name, so one terminal shows the whole cell.
"""

from __future__ import annotations

import dataclasses
import enum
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
        status_period_s: how often `status_due` asks for a status line.
    """

    def __init__(self, out: TextIO | None = None, *, status_period_s: float = 5.0) -> None:
        self._out = out or sys.stdout
        self.status_period_s = status_period_s
        self.summarised: dict[str, int] = {}
        self._last_state: tuple[str, int] | None = None
        self._last_status_t = time.monotonic()
        self._summarised_at_status: dict[str, int] = {}

    def line(self, source: str, text: str) -> None:
        """Print one line under `source` (a daemon's name, "cell", "bus")."""
        stamp = time.strftime("%H:%M:%S") + f".{int(time.time() * 1e3) % 1000:03d}"
        print(f"{stamp} {source:<10} {text}", file=self._out, flush=True)

    def event(self, key: Key, msg: Message) -> None:
        """Show one protocol message (or count it, for the summarised streams)."""
        if key.code in SUMMARISED:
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

    def status_due(self) -> bool:
        """True when the periodic status line should be printed."""
        return time.monotonic() - self._last_status_t >= self.status_period_s

    def status(self, alive: Iterable[str], extra: str = "") -> None:
        """Print which daemons are up and the rates of the summarised streams."""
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
