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
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence

from protocol.errors import RegisterError
from protocol.g64.memory import check_cycle
from protocol.g64.registers import (
    DAC_ADDRESSES,
    ENCODER_ADDRESSES,
    LIMIT_SWITCH_ADDRESS,
    RegisterMap,
)
from sim.plant import Plant

log = logging.getLogger(__name__)

_ENCODER_BYTE: dict[int, tuple[int, int]] = {
    address: (joint, shift)
    for joint, (hi, lo) in enumerate(ENCODER_ADDRESSES)
    for address, shift in ((hi, 8), (lo, 0))
}
"""Encoder address → (joint, bit shift of that byte in the 16-bit count)."""


class PlantRegisterMap(RegisterMap):
    """`RegisterMap` over an in-process `Plant`.

    Args:
        plant: the plant to drive and read.
        lockstep_dt_s: if set, each bus cycle that reads an encoder first advances the
            plant by this much simulated time.

    Attributes:
        rejected: bus cycles refused with RegisterError (bad address or value).
    """

    def __init__(self, plant: Plant, lockstep_dt_s: float | None = None) -> None:
        if lockstep_dt_s is not None and not (math.isfinite(lockstep_dt_s) and lockstep_dt_s > 0):
            raise ValueError(f"lockstep_dt_s must be > 0, got {lockstep_dt_s!r}")
        self.plant = plant
        self.lockstep_dt_s = lockstep_dt_s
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
        """Set DACs atomically: every address and value is checked before any is applied."""
        self._check(values, ())
        if values:
            dacs = [values.get(a, d) for a, d in zip(DAC_ADDRESSES, self.plant.dacs, strict=True)]
            self.plant.set_dacs(dacs)

    async def read(self, addresses: Sequence[int]) -> bytes:
        """Read bytes from one instant; in lock-step, an encoder read first advances the plant."""
        self._check({}, addresses)
        if self.lockstep_dt_s is not None and any(a in _ENCODER_BYTE for a in addresses):
            self.plant.step(self.lockstep_dt_s)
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
            else:
                out.append(dacs[address])
        return bytes(out)
