"""An in-memory G64 register map: the backend for unit tests and bench bring-up.

Writes land in DAC registers; encoders and limit switches are set with `poke`
(what a plant would do).  Multi-address cycles are atomic: everything is checked
before anything is applied.  The status register is a `DriveWatchdog`'s; by default it
never trips on its own (nothing here moves), `watchdog_s` and `clock` give it a timer,
checked at every bus cycle (nothing else can see the DACs in between).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence

from protocol.errors import RegisterError
from protocol.g64.registers import (
    DAC_ADDRESSES,
    DAC_ZERO,
    READABLE,
    STATUS_ADDRESS,
    WRITABLE,
    RegisterMap,
    check_byte,
)
from protocol.g64.watchdog import DriveWatchdog

log = logging.getLogger(__name__)


def check_cycle(values: Mapping[int, int], addresses: Sequence[int]) -> None:
    """Raise RegisterError unless each write is a byte to a writable address, each read readable."""
    for address, value in values.items():
        if address not in WRITABLE:
            raise RegisterError(f"&{address:X} is not writable")
        if isinstance(value, bool) or not isinstance(value, int):
            raise RegisterError(f"value {value!r} for &{address:X} is not an integer")
        check_byte(address, value)
    for address in addresses:
        if address not in READABLE:
            raise RegisterError(f"&{address:X} is not readable")


class MemoryRegisterMap(RegisterMap):
    """Byte registers in a dict; DACs start at zero drive (0x80), everything else at 0.

    Args:
        watchdog_s: the drive watchdog's timeout (None: it never trips on its own).
        clock: the watchdog's clock, seconds (default `time.monotonic`).
    """

    def __init__(
        self, watchdog_s: float | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.registers: dict[int, int] = dict.fromkeys(READABLE - {STATUS_ADDRESS}, 0)
        self.registers.update(dict.fromkeys(DAC_ADDRESSES, DAC_ZERO))
        self.clock = clock
        self.watchdog = DriveWatchdog(watchdog_s)
        self.cycles = 0

    async def read(self, addresses: Sequence[int]) -> bytes:
        """Read byte registers from one instant."""
        return await self.exchange({}, addresses)

    async def write(self, values: Mapping[int, int]) -> None:
        """Write DAC registers atomically."""
        await self.exchange(values, ())

    async def exchange(self, values: Mapping[int, int], addresses: Sequence[int]) -> bytes:
        """One bus cycle; nothing is written if any part of it is invalid."""
        check_cycle(values, addresses)
        now_s = self.clock()
        if self.watchdog.poll(
            now_s, driving=any(self.registers[a] != DAC_ZERO for a in DAC_ADDRESSES)
        ):
            log.warning("drive watchdog tripped: DACs at zero drive")
            self.registers.update(dict.fromkeys(DAC_ADDRESSES, DAC_ZERO))
        self.registers.update(self.watchdog.dac_writes(values, now_s))
        self.cycles += 1
        return bytes(
            self.watchdog.status if a == STATUS_ADDRESS else self.registers[a] for a in addresses
        )

    def poke(self, values: Mapping[int, int]) -> None:
        """Set any readable register, as the hardware behind the bus would (encoders, switches).

        The status register is the watchdog's own, not pokeable.
        """
        for address, value in values.items():
            if address not in self.registers:
                raise RegisterError(f"&{address:X} is not a register")
            check_byte(address, value)
        self.registers.update(values)
