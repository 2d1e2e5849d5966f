"""The G64 bus register map of §3.5 and the interface every backend implements.

    joint      DAC      encoder hi  encoder lo
    base       &AF404   &AF400      &AF401
    shoulder   &AF406   &AF402      &AF403
    elbow      &AF504   &AF500      &AF501
    limits     &AF408   (extension: bit0 base, bit1 shoulder, bit2 elbow; 1 = switch made.
                         The 1990 cell read the switches through a PC LabCard.)
    status     &AF409   (extension: the drive watchdog, `protocol.g64.watchdog`.  Read:
                         bit0 = watchdog tripped (latched), bits 1-7 read 0.  Write: bit0
                         set re-arms the watchdog; other bits are ignored (write 0).)

DACs are 8-bit offset binary: 0x80 is zero drive, 0x00 full negative, 0xFF full
positive.  Encoders are 16-bit up/down counters (LS2000) that wrap around;
80 / 83 / 80 counts per degree.

The drive watchdog (as real amplifier boards have it): when no DAC write has arrived
for `watchdog_s` (default 30 ms = 3 servo periods at 100 Hz) every DAC goes to zero
drive and the status register's bit 0 latches.  While it is latched, DAC writes are
ignored (the DACs stay at 0x80; the cycle itself succeeds, so its reads still report
the trip); a write of bit 0 to the status register re-arms it at the end of that cycle
(so the re-arming cycle's own DAC writes are still ignored).  Details in
`protocol.g64.watchdog` and protocol/PROTOCOL.md §6.1.

Backends: in-memory (`MemoryRegisterMap`), the sim's plant, the sim daemon over Zenoh,
and the serial bridge.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from typing import Self

from protocol.bounds import ADDRESS_MAX as ADDRESS_MAX
from protocol.errors import RegisterError

DAC_ADDRESSES: tuple[int, int, int] = (0xAF404, 0xAF406, 0xAF504)
ENCODER_ADDRESSES: tuple[tuple[int, int], tuple[int, int], tuple[int, int]] = (
    (0xAF400, 0xAF401),
    (0xAF402, 0xAF403),
    (0xAF500, 0xAF501),
)
LIMIT_SWITCH_ADDRESS = 0xAF408
STATUS_ADDRESS = 0xAF409
"""The drive watchdog's status register (bit 0 tripped, latched; write bit 0 to re-arm)."""
STATUS_WATCHDOG_TRIPPED = 0x01
DAC_ZERO = 0x80
COUNTER_MODULUS = 1 << 16

READABLE: frozenset[int] = frozenset(a for pair in ENCODER_ADDRESSES for a in pair) | {
    LIMIT_SWITCH_ADDRESS,
    STATUS_ADDRESS,
    *DAC_ADDRESSES,
}
WRITABLE: frozenset[int] = frozenset(DAC_ADDRESSES) | {STATUS_ADDRESS}


def check_byte(address: int, value: int) -> None:
    """Raise RegisterError unless `value` fits a byte register."""
    if not 0 <= value <= 0xFF:
        raise RegisterError(f"value {value} for &{address:X} is not a byte")


class RegisterMap(abc.ABC):
    """Byte-wide register access on the G64 bus.  All backends implement this.

    A read or write of several addresses is one bus cycle: backends must apply a
    multi-address write atomically and return a multi-address read from one instant.
    """

    @abc.abstractmethod
    async def read(self, addresses: Sequence[int]) -> bytes:
        """Read byte registers; raises RegisterError for an unreadable address."""

    @abc.abstractmethod
    async def write(self, values: Mapping[int, int]) -> None:
        """Write byte registers; raises RegisterError for an unwritable address or bad value."""

    async def exchange(self, values: Mapping[int, int], addresses: Sequence[int]) -> bytes:
        """One bus cycle: write `values`, then read `addresses` (remote backends: one trip)."""
        await self.write(values)
        return await self.read(addresses)

    async def open(self) -> None:  # noqa: B027 - optional hook
        """Connect the backend (remote maps open their transport); the default has nothing to do."""

    async def close(self) -> None:  # noqa: B027 - optional hook
        """Release the backend; the default has nothing to release."""

    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()
