"""The plant behind the G64 register map: what the controller's bus cycles see (§3.5).

DAC writes set the plant's drive; encoder reads return the 16-bit counters as hi/lo
bytes; the limit-switch byte has bit 0 base, bit 1 shoulder, bit 2 elbow.  Addresses
and layout come from `protocol.g64.registers`.

Two timing modes:

* real time (``lockstep_dt_s=None``): the owner steps the plant in its own loop; bus
  cycles only sample it;
* lock-step: every bus cycle that reads an encoder first advances the plant by
  ``lockstep_dt_s`` (in physics sub-steps), so an unthrottled controller gets
  deterministic simulated time: one servo period per cycle.

The drive watchdog (`protocol.g64.watchdog`, status register &AF409) runs on the plant's
simulated time: `enforce_watchdog` zeroes the plant's drive when no DAC write has come
for `watchdog.timeout_s` of it.  It must run after every physics step: the lock-step
mode here does that itself; in real time the owner that steps the plant calls it
(`sim.daemon.SimWorld` does), and every bus cycle checks it first as well.

What simulated time means for it: in real time the plant's time follows the wall clock,
so the watchdog behaves as an amplifier board's would (and if the sim itself falls behind
and then catches up, the plant really ran that stretch of its time on the old drive: a
trip then is the plant's truth, not a false alarm).  At ``--speed X`` a real-time
controller's period is X periods of simulated time, so the watchdog trips unless its
timeout is scaled by X too (``--speed`` is meant for runs without a controller).  In
lock-step, time moves only with the controller's encoder-reading cycles: a dead
controller freezes the world, stale drive and all, and nothing moves until time moves
again; what the watchdog catches there is a controller that keeps cycling without its
DAC writes arriving (lost or refused writes) for `timeout_s` of simulated time, i.e.
`timeout_s / lockstep_dt_s` cycles (3 at the defaults).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from protocol.errors import RegisterError
from protocol.g64.memory import check_cycle
from protocol.g64.registers import (
    DAC_ADDRESSES,
    DAC_ZERO,
    ENCODER_ADDRESSES,
    LIMIT_SWITCH_ADDRESS,
    STATUS_ADDRESS,
    RegisterMap,
)
from protocol.g64.watchdog import DriveWatchdog
from sim.plant import Plant

log = logging.getLogger(__name__)

_ENCODER_BYTE: dict[int, tuple[int, int]] = {
    address: (joint, shift)
    for joint, (hi, lo) in enumerate(ENCODER_ADDRESSES)
    for address, shift in ((hi, 8), (lo, 0))
}
"""Encoder address → (joint, bit shift of that byte in the 16-bit count)."""

JOINTS: tuple[str, str, str] = ("base", "shoulder", "elbow")


@dataclass(frozen=True, slots=True)
class WatchdogTrip:
    """One trip of the drive watchdog: when (plant time) and the drive it cut.

    Attributes:
        t_s: the plant's simulated time of the trip.
        dacs: the DAC codes in force just before (all zero drive afterwards).
    """

    t_s: float
    dacs: tuple[int, int, int]

    @property
    def zeroed(self) -> tuple[str, ...]:
        """The joints that were being driven (DAC not at zero drive)."""
        return tuple(j for j, d in zip(JOINTS, self.dacs, strict=True) if d != DAC_ZERO)


def enforce_watchdog(watchdog: DriveWatchdog, plant: Plant) -> WatchdogTrip | None:
    """Check the watchdog at the plant's time; if it trips now, zero the plant's drive.

    Cheap (a comparison or two): call it after every physics step.
    """
    if not watchdog.poll(plant.t_s, driving=plant.dacs != (DAC_ZERO, DAC_ZERO, DAC_ZERO)):
        return None
    trip = WatchdogTrip(plant.t_s, plant.dacs)
    plant.set_dacs((DAC_ZERO, DAC_ZERO, DAC_ZERO))
    log.warning(
        "t=%.3f s: drive watchdog tripped, no DAC write for %.0f ms: drive %s zeroed",
        trip.t_s,
        (watchdog.timeout_s or 0.0) * 1e3,
        ", ".join(trip.zeroed),
    )
    return trip


class PlantRegisterMap(RegisterMap):
    """`RegisterMap` over an in-process `Plant`.

    Args:
        plant: the plant to drive and read.
        lockstep_dt_s: if set, each bus cycle that reads an encoder first advances the
            plant by this much simulated time.
        watchdog: the drive watchdog on the plant's time (default: a new one with the
            default 30 ms timeout); share one with whoever steps the plant in real time.

    Attributes:
        rejected: bus cycles refused with RegisterError (bad address or value).
    """

    def __init__(
        self,
        plant: Plant,
        lockstep_dt_s: float | None = None,
        watchdog: DriveWatchdog | None = None,
    ) -> None:
        if lockstep_dt_s is not None and not (math.isfinite(lockstep_dt_s) and lockstep_dt_s > 0):
            raise ValueError(f"lockstep_dt_s must be > 0, got {lockstep_dt_s!r}")
        self.plant = plant
        self.lockstep_dt_s = lockstep_dt_s
        self.watchdog = watchdog if watchdog is not None else DriveWatchdog()
        self.rejected = 0

    def _check(self, values: Mapping[int, int], addresses: Sequence[int]) -> None:
        """Validate a whole cycle before any of it happens; count and log a refusal."""
        try:
            check_cycle(values, addresses)
        except RegisterError as err:
            self.rejected += 1
            log.warning("G64 cycle refused: %s", err)
            raise

    async def exchange(self, values: Mapping[int, int], addresses: Sequence[int]) -> bytes:
        """One bus cycle, checked as a whole: a bad read address also keeps the writes out."""
        self._check(values, addresses)
        await self.write(values)
        return await self.read(addresses)

    async def write(self, values: Mapping[int, int]) -> None:
        """Set DACs atomically (every address and value checked first), as the watchdog allows."""
        self._check(values, ())
        enforce_watchdog(self.watchdog, self.plant)
        writes = self.watchdog.dac_writes(values, self.plant.t_s)
        if writes:
            dacs = [writes.get(a, d) for a, d in zip(DAC_ADDRESSES, self.plant.dacs, strict=True)]
            self.plant.set_dacs(dacs)

    def _advance(self, dt_s: float) -> None:
        """Lock-step: step the plant physics step by physics step, the watchdog after each."""
        n = max(1, math.ceil(dt_s / self.plant.params.physics_dt_s - 1e-9))
        for _ in range(n):
            self.plant.step(dt_s / n)
            enforce_watchdog(self.watchdog, self.plant)

    async def read(self, addresses: Sequence[int]) -> bytes:
        """Read bytes from one instant; in lock-step, an encoder read first advances the plant."""
        self._check({}, addresses)
        if self.lockstep_dt_s is not None and any(a in _ENCODER_BYTE for a in addresses):
            self._advance(self.lockstep_dt_s)
        enforce_watchdog(self.watchdog, self.plant)
        counts = self.plant.encoder_counts
        switches = self.plant.limit_switches
        dacs = dict(zip(DAC_ADDRESSES, self.plant.dacs, strict=True))
        out = bytearray()
        for address in addresses:
            if address in _ENCODER_BYTE:
                joint, shift = _ENCODER_BYTE[address]
                out.append((counts[joint] >> shift) & 0xFF)
            elif address == LIMIT_SWITCH_ADDRESS:
                out.append(sum(1 << j for j, made in enumerate(switches) if made))
            elif address == STATUS_ADDRESS:
                out.append(self.watchdog.status)
            else:
                out.append(dacs[address])
        return bytes(out)
