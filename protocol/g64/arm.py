"""The arm as the controller sees it through the G64 bus: 3 DACs, 3 encoders, limits, status.

`G64Arm.cycle` is one servo-period bus cycle (write the DACs, read encoders, switches
and the drive watchdog's status in one trip; `protocol.g64.watchdog`).  After a trip the
controller re-arms the watchdog with `rearm=True` on a cycle that writes zero drive or
a hold (that cycle's DAC writes are still ignored by the board).  Encoders are 16-bit
counters that wrap; `EncoderUnwrapper` turns successive raw readings into continuous
counts (valid while a joint moves less than half the counter range, 32,768 counts ≈
400°, between two readings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.errors import RegisterError
from protocol.g64.registers import (
    COUNTER_MODULUS,
    DAC_ADDRESSES,
    ENCODER_ADDRESSES,
    LIMIT_SWITCH_ADDRESS,
    STATUS_ADDRESS,
    STATUS_WATCHDOG_TRIPPED,
    RegisterMap,
)

READ_CYCLE: tuple[int, ...] = (
    *(a for pair in ENCODER_ADDRESSES for a in pair),
    LIMIT_SWITCH_ADDRESS,
    STATUS_ADDRESS,
)
"""Addresses one cycle reads: base hi, lo, shoulder hi, lo, elbow hi, lo, limits, status."""


@dataclass(frozen=True, slots=True)
class ArmReading:
    """What one bus cycle read: raw counts, limit switches (True = made), the watchdog latch.

    `watchdog_tripped`: the drive watchdog has tripped and the DACs are held at zero drive
    until the controller re-arms it (`protocol.g64.watchdog`).
    """

    counts: tuple[int, int, int]
    limits: tuple[bool, bool, bool]
    watchdog_tripped: bool = False


def parse_reading(data: bytes) -> ArmReading:
    """The 8 bytes of `READ_CYCLE` → ArmReading."""
    if len(data) != len(READ_CYCLE):
        raise RegisterError(f"arm cycle read {len(data)} bytes, expected {len(READ_CYCLE)}")
    counts = (data[0] << 8 | data[1], data[2] << 8 | data[3], data[4] << 8 | data[5])
    switches = data[6]
    return ArmReading(
        counts,
        (bool(switches & 1), bool(switches & 2), bool(switches & 4)),
        bool(data[7] & STATUS_WATCHDOG_TRIPPED),
    )


def _writes(dacs: tuple[int, int, int] | None, rearm: bool) -> dict[int, int]:
    """One cycle's writes: the three DACs (unless None) and the watchdog re-arm."""
    writes = {} if dacs is None else dict(zip(DAC_ADDRESSES, (int(d) for d in dacs), strict=True))
    if rearm:
        writes[STATUS_ADDRESS] = STATUS_WATCHDOG_TRIPPED
    return writes


class G64Arm:
    """The controller's handle on the arm: one call per servo period.

    Args:
        regmap: any backend (memory, the sim's plant, remote over a transport).
    """

    def __init__(self, regmap: RegisterMap) -> None:
        self.regmap = regmap

    async def cycle(self, dacs: tuple[int, int, int] | None, *, rearm: bool = False) -> ArmReading:
        """Write the three DACs (None: leave them), read encoders, switches and status: one cycle.

        `rearm` also re-arms a tripped drive watchdog (the board ignores this cycle's DACs).
        """
        return parse_reading(await self.regmap.exchange(_writes(dacs, rearm), READ_CYCLE))

    async def write_dacs(self, dacs: tuple[int, int, int], *, rearm: bool = False) -> None:
        """Write the three DACs in one bus cycle (no read); `rearm` as for `cycle`."""
        await self.regmap.write(_writes(dacs, rearm))


class EncoderUnwrapper:
    """Raw 16-bit counts → continuous counts, one reading at a time.

    Args:
        offset_counts: continuous counts of the first reading's raw value 0 (a calibration offset).
    """

    def __init__(self, offset_counts: tuple[int, int, int] = (0, 0, 0)) -> None:
        self._offset = np.asarray(offset_counts, dtype=np.int64)
        self._last_raw: npt.NDArray[np.int64] | None = None
        self._total: npt.NDArray[np.int64] = self._offset.copy()

    def update(self, raw: tuple[int, int, int] | npt.ArrayLike) -> tuple[int, int, int]:
        """Feed one raw reading; returns continuous counts (shortest way round since the last)."""
        now = np.asarray(raw, dtype=np.int64) % COUNTER_MODULUS
        if self._last_raw is None:
            # First reading: the raw value as signed, so a joint just below zero reads negative.
            self._total = self._offset + np.where(
                now >= COUNTER_MODULUS // 2, now - COUNTER_MODULUS, now
            )
        else:
            half = COUNTER_MODULUS // 2
            self._total = self._total + (now - self._last_raw + half) % COUNTER_MODULUS - half
        self._last_raw = now
        t = self._total
        return (int(t[0]), int(t[1]), int(t[2]))

    def reset(self, counts: tuple[int, int, int]) -> None:
        """Declare the current position to be `counts` (after calibrating on the limit switches)."""
        self._total = np.asarray(counts, dtype=np.int64)


def counts_to_raw(counts: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Continuous counts → what the 16-bit counters show."""
    return np.asarray(counts, dtype=np.int64) % COUNTER_MODULUS
