"""The drive-side watchdog of a G64 amplifier board: no DAC write for a while → zero drive.

Real servo amplifiers cut their drive when the controller stops talking to them; the
1990 rack had nothing of the kind, and a dead controller left the arm driving on its
last DAC values (measured: into the bench).  Every register-map backend that stands for
hardware (the sim's plant, the serial bridge in front of it, a real bridge) keeps one
`DriveWatchdog` on its own clock and follows these rules (protocol/PROTOCOL.md §6.1):

* Every bus cycle that writes at least one DAC feeds the watchdog (restarts its timer).
* When `timeout_s` passes without such a write while some DAC drives (is not at zero
  drive), the watchdog trips: the backend sets every DAC to zero drive (0x80) at once,
  and the trip is latched in bit 0 of the status register `STATUS_ADDRESS` (&AF409).
  Backends check it at least on every physics step (the sim) or timer tick (hardware),
  so it fires even when no cycle ever comes again, and again at the start of every bus
  cycle (a cycle that comes too late finds it tripped).
  With every DAC at zero drive there is nothing to cut, and it does not trip: not at
  power-up before the controller's first write, not after a controller zeroed its drive
  and exited cleanly, not while the arm is stopped; so every trip the operator hears
  of cut real drive.
* While tripped, DAC writes are ignored and counted (`refused_writes` for non-zero
  drive): the DACs stay at zero, so a controller that has not seen the trip cannot move
  the arm on stale commands.  The cycle is not refused — its reads still answer, and
  the status byte among them tells the controller what happened.  (Refusing the cycle
  would look like a broken link and hide the cause.)
* A write with bit 0 set to the status register re-arms a tripped watchdog at the end of
  that cycle: the latch clears and the watchdog is as at power-up (the next DAC write
  starts the timer).  The re-arming cycle's own DAC writes are still judged tripped,
  i.e. ignored, so a re-arm can never move the arm; drive resumes with the next cycle's
  DAC writes.  A re-arm of a watchdog that has not tripped does nothing (it does not
  feed it: only DAC writes do).

The class has no clock of its own: the caller passes `now_s` on the backend's clock
(the plant's simulated time, a monotonic timer, …).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from protocol.g64.registers import (
    DAC_ADDRESSES,
    DAC_ZERO,
    STATUS_ADDRESS,
    STATUS_WATCHDOG_TRIPPED,
)

DEFAULT_WATCHDOG_S = 0.03
"""Three servo periods of the controller's 100 Hz loop."""

_EPS_S = 1e-9
"""Clock slack: a write exactly `timeout_s` ago counts as overdue despite float rounding."""


class DriveWatchdog:
    """The timer and the latch of one drive watchdog.

    Args:
        timeout_s: zero drive after this long without a DAC write; None: never trips on its
            own (a bare register file such as `MemoryRegisterMap` by default).

    Attributes:
        tripped: the latch (status bit 0).
        trips: how many times it has tripped.
        refused_writes: DAC writes of non-zero drive ignored while tripped.
    """

    def __init__(self, timeout_s: float | None = DEFAULT_WATCHDOG_S) -> None:
        if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"watchdog timeout must be > 0 s, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self.tripped = False
        self.trips = 0
        self.refused_writes = 0
        self._fed_s: float | None = None
        """When the last DAC write came (None: none since power-up or the last re-arm)."""

    @property
    def status(self) -> int:
        """The status register's byte."""
        return STATUS_WATCHDOG_TRIPPED if self.tripped else 0

    def poll(self, now_s: float, *, driving: bool) -> bool:
        """Trip if the timer ran out while `driving`; True only at the instant it trips.

        Args:
            now_s: the backend's clock.
            driving: whether any DAC is off zero drive now (the backend's DACs).

        Returns:
            True when it trips now: the backend must zero every DAC at once.
        """
        if (
            self.tripped
            or not driving
            or self.timeout_s is None
            or self._fed_s is None
            or now_s < self._fed_s + self.timeout_s - _EPS_S
        ):
            return False
        self.tripped = True
        self.trips += 1
        return True

    def dac_writes(self, values: Mapping[int, int], now_s: float) -> dict[int, int]:
        """The watchdog's part of one bus cycle's (checked) writes: the DAC writes to apply.

        Call `poll` first.  Armed: the DAC writes are returned and feed the timer.
        Tripped: none are returned (non-zero drive is counted in `refused_writes`).  A
        status write with bit 0 set re-arms a tripped watchdog afterwards.
        """
        dacs = {a: v for a, v in values.items() if a in DAC_ADDRESSES}
        if self.tripped:
            if any(v != DAC_ZERO for v in dacs.values()):
                self.refused_writes += 1
            if values.get(STATUS_ADDRESS, 0) & STATUS_WATCHDOG_TRIPPED:
                self.tripped = False
                self._fed_s = None
            return {}
        if dacs:
            self._fed_s = now_s
        return dacs
