"""The drive watchdog (protocol.g64.watchdog) on the in-memory map with a hand-moved clock."""

from __future__ import annotations

import pytest

from protocol.codec import decode, encode
from protocol.g64 import G64Arm, MemoryRegisterMap
from protocol.g64.registers import DAC_ADDRESSES, STATUS_ADDRESS
from protocol.g64.watchdog import DriveWatchdog
from protocol.messages import G64Reply, G64Request

ZERO = bytes([0x80] * 3)


class Clock:
    """Seconds that move only when the test says so."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


async def test_memory_map_zeroes_and_latches_then_refuses_drive_until_re_armed() -> None:
    clock = Clock()
    regmap = MemoryRegisterMap(watchdog_s=0.03, clock=clock)
    arm = G64Arm(regmap)
    assert not (await arm.cycle((0x90, 0xA0, 0x70))).watchdog_tripped
    clock.now_s = 0.029
    assert await regmap.read(DAC_ADDRESSES) == bytes([0x90, 0xA0, 0x70])
    clock.now_s = 0.030
    reading = await arm.cycle(None)
    assert reading.watchdog_tripped and await regmap.read(DAC_ADDRESSES) == ZERO
    # Latched: drive is ignored (the cycle is not refused), however long it goes on.
    for _ in range(5):
        clock.now_s += 0.01
        assert (await arm.cycle((0xFF, 0x80, 0x80))).watchdog_tripped
    assert await regmap.read(DAC_ADDRESSES) == ZERO
    assert regmap.watchdog.refused_writes == 5 and regmap.watchdog.trips == 1
    # The re-arming cycle's own DACs are still ignored; the next cycle drives again.
    assert not (await arm.cycle((0xFF, 0x80, 0x80), rearm=True)).watchdog_tripped
    assert await regmap.read(DAC_ADDRESSES) == ZERO
    await arm.write_dacs((0xFF, 0x80, 0x80))
    assert await regmap.read(DAC_ADDRESSES) == bytes([0xFF, 0x80, 0x80])


async def test_writes_every_period_keep_it_armed_and_reads_do_not() -> None:
    clock = Clock()
    regmap = MemoryRegisterMap(watchdog_s=0.03, clock=clock)
    arm = G64Arm(regmap)
    for _ in range(100):
        clock.now_s += 0.01
        assert not (await arm.cycle((0xC0, 0x80, 0x80))).watchdog_tripped
    for _ in range(2):
        clock.now_s += 0.01
        assert not (await arm.cycle(None)).watchdog_tripped
    clock.now_s += 0.01
    assert (await arm.cycle(None)).watchdog_tripped
    assert regmap.watchdog.trips == 1


async def test_a_status_write_neither_feeds_nor_re_arms_an_armed_watchdog() -> None:
    clock = Clock()
    regmap = MemoryRegisterMap(watchdog_s=0.03, clock=clock)
    await regmap.write({DAC_ADDRESSES[0]: 0xC0})
    clock.now_s = 0.02
    await regmap.write({STATUS_ADDRESS: 0x01})
    clock.now_s = 0.03
    assert await regmap.read([STATUS_ADDRESS]) == b"\x01"


async def test_at_zero_drive_there_is_nothing_to_cut_and_no_trip() -> None:
    clock = Clock()
    regmap = MemoryRegisterMap(watchdog_s=0.03, clock=clock)
    arm = G64Arm(regmap)
    await arm.cycle((0x90, 0x80, 0x80))
    await arm.write_dacs((0x80, 0x80, 0x80))  # a controller zeroing its drive, then gone
    clock.now_s = 10.0
    assert not (await arm.cycle(None)).watchdog_tripped
    await arm.write_dacs((0x80, 0x80, 0x81))  # the least drive is drive
    clock.now_s = 10.03
    assert (await arm.cycle(None)).watchdog_tripped


async def test_no_write_since_power_up_no_trip_and_the_default_memory_map_never_trips() -> None:
    clock = Clock()
    regmap = MemoryRegisterMap(watchdog_s=0.03, clock=clock)
    clock.now_s = 10.0
    assert await regmap.read([STATUS_ADDRESS]) == b"\x00"
    bare = MemoryRegisterMap()
    await bare.write({DAC_ADDRESSES[0]: 0xC0})
    assert bare.watchdog.timeout_s is None
    assert not bare.watchdog.poll(1e9, driving=True)
    with pytest.raises(Exception, match="not a register"):
        bare.poke({STATUS_ADDRESS: 1})


def test_timeout_must_be_positive() -> None:
    for bad in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="watchdog timeout"):
            DriveWatchdog(bad)


GOLDEN_STATUS_READ = bytes.fromhex(
    "85a17601a163ab6736342d72657175657374a67265715f696407a677726974657390"
    "a5726561647392ce000af408ce000af409"
)
GOLDEN_STATUS_REPLY = bytes.fromhex(
    "85a17601a163a96736342d7265706c79a67265715f696407a464617461c4020401a56572726f72a0"
)
GOLDEN_REARM = bytes.fromhex(
    "85a17601a163ab6736342d72657175657374a67265715f696408a67772697465739492ce000af404cc80"
    "92ce000af406cc8092ce000af504cc8092ce000af40901a5726561647390"
)


def test_golden_status_read_and_rearm_bytes() -> None:
    """PROTOCOL.md §6.1's examples: what a hardware bridge must accept and answer."""
    read = G64Request(req_id=7, writes=(), reads=(0xAF408, STATUS_ADDRESS))
    reply = G64Reply(req_id=7, data=bytes([0x04, 0x01]))
    rearm = G64Request(
        req_id=8,
        writes=(*((a, 0x80) for a in DAC_ADDRESSES), (STATUS_ADDRESS, 0x01)),
        reads=(),
    )
    for msg, golden in (
        (read, GOLDEN_STATUS_READ),
        (reply, GOLDEN_STATUS_REPLY),
        (rearm, GOLDEN_REARM),
    ):
        assert encode(msg) == golden and decode(golden) == msg
