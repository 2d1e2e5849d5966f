"""An in-memory G64 register map: the backend for unit tests and bench bring-up.

Writes land in DAC registers; encoders and limit switches are set with `poke`
(what a plant would do).  Multi-address cycles are atomic: everything is checked
before anything is applied.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

from protocol.errors import RegisterError
from protocol.g64.registers import (
    DAC_ADDRESSES,
    DAC_ZERO,
    READABLE,
    WRITABLE,
    RegisterMap,
    check_byte,
)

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
    """Byte registers in a dict; DACs start at zero drive (0x80), everything else at 0."""

    def __init__(self) -> None:
        self.registers: dict[int, int] = dict.fromkeys(READABLE, 0)
        self.registers.update(dict.fromkeys(DAC_ADDRESSES, DAC_ZERO))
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
        self.registers.update(values)
        self.cycles += 1
        return bytes(self.registers[a] for a in addresses)

    def poke(self, values: Mapping[int, int]) -> None:
        """Set any readable register, as the hardware behind the bus would (encoders, switches)."""
        for address, value in values.items():
            if address not in READABLE:
                raise RegisterError(f"&{address:X} is not a register")
            check_byte(address, value)
        self.registers.update(values)
