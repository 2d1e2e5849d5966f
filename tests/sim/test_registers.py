"""PlantRegisterMap: golden bytes, wrap-around, atomic refusal, lock-step time, watchdog."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import RegisterError
from protocol.g64.registers import (
    DAC_ADDRESSES,
    ENCODER_ADDRESSES,
    LIMIT_SWITCH_ADDRESS,
    STATUS_ADDRESS,
    RegisterMap,
)
from protocol.g64.watchdog import DriveWatchdog
from sim.params import PlantParams
from sim.plant import Plant
from sim.registers import PlantRegisterMap, enforce_watchdog
from tests.sim.helpers import ENCODERS, quiet_plant


async def test_golden_bytes_of_encoders_switches_and_dacs() -> None:
    # 10° → 800 = 0x0320; −20° → −1660 → 0xF984 (wrapped); 180° → 14400 = 0x3840, switch made
    regmap = PlantRegisterMap(quiet_plant((10.0, -20.0, 180.0)))
    assert isinstance(regmap, RegisterMap)
    data = await regmap.read([*ENCODERS, LIMIT_SWITCH_ADDRESS, *DAC_ADDRESSES])
    assert data == bytes([0x03, 0x20, 0xF9, 0x84, 0x38, 0x40, 0b100, 0x80, 0x80, 0x80])
    await regmap.write({0xAF404: 0x9A, 0xAF504: 0x12})
    assert regmap.plant.dacs == (0x9A, 0x80, 0x12)
    assert await regmap.read([0xAF504, 0xAF406, 0xAF404]) == bytes([0x12, 0x80, 0x9A])


async def test_encoder_wraps_through_zero_as_the_joint_moves() -> None:
    plant = quiet_plant((0.1, 0.0, 180.0))  # base count 8: a few counts from the wrap
    plant.jam(1)
    plant.jam(2)
    regmap = PlantRegisterMap(plant, lockstep_dt_s=0.01)
    seen = []
    for _ in range(21):  # drive the base negative, writing every cycle as a controller does
        data = await regmap.exchange({0xAF404: 0x50}, ENCODER_ADDRESSES[0])
        seen.append(int.from_bytes(data, "big"))
    assert seen[0] < 100 and seen[-1] > 65000  # 0 → 0xFFFF and downwards
    assert plant.q_deg[0] < 0.0
    assert seen[-1] == plant.encoder_counts[0]


@pytest.mark.parametrize(
    "values",
    [
        {0xAF404: 0x90, 0xAF400: 0x10},  # an encoder is not writable
        {0xAF404: 0x90, 0xAF406: 0x100},  # not a byte
        {0xAF404: 0x90, 0xAF406: -1},
        {0xAF404: 0x90, 0xAF406: 1.5},
        {0xAF404: 0x90, 0xAF406: True},
        {0x12345: 0x00},
    ],
)
async def test_bad_writes_raise_and_apply_nothing(values: dict[int, object]) -> None:
    regmap = PlantRegisterMap(quiet_plant())
    with pytest.raises(RegisterError):
        await regmap.write(values)  # type: ignore[arg-type]
    assert regmap.plant.dacs == (0x80, 0x80, 0x80)
    assert regmap.rejected == 1


async def test_bad_reads_raise_without_advancing_time() -> None:
    regmap = PlantRegisterMap(quiet_plant(), lockstep_dt_s=0.005)
    with pytest.raises(RegisterError, match="AF405"):
        await regmap.read([0xAF400, 0xAF405])
    with pytest.raises(RegisterError):
        await regmap.exchange({0xAF404: 0x90}, [0xAF999])
    assert regmap.plant.t_s == 0.0
    assert regmap.plant.dacs == (0x80, 0x80, 0x80)  # the cycle's good write was kept out too
    assert regmap.rejected == 2


async def test_lockstep_advances_per_encoder_cycle_only() -> None:
    regmap = PlantRegisterMap(quiet_plant(), lockstep_dt_s=0.005)
    await regmap.read([LIMIT_SWITCH_ADDRESS, 0xAF404])
    assert regmap.plant.t_s == 0.0
    for _ in range(10):
        await regmap.exchange({0xAF404: 0xA0}, ENCODERS)
    assert regmap.plant.t_s == pytest.approx(0.05)


async def test_lockstep_runs_are_deterministic_and_real_time_mode_only_samples() -> None:
    async def run() -> list[bytes]:
        regmap = PlantRegisterMap(Plant(PlantParams(), seed=11), lockstep_dt_s=0.002)
        return [
            await regmap.exchange({0xAF404: 0x80 + k, 0xAF406: 0xC0}, ENCODERS) for k in range(50)
        ]

    assert await run() == await run()
    plant = quiet_plant()
    regmap = PlantRegisterMap(plant)
    before = await regmap.exchange({0xAF404: 0xFF}, ENCODERS)
    assert await regmap.read(ENCODERS) == before and plant.t_s == 0.0
    plant.step(0.2)  # the owner steps it
    assert await regmap.read(ENCODERS) != before


def test_bad_lockstep_period() -> None:
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError):
            PlantRegisterMap(quiet_plant(), lockstep_dt_s=bad)


@settings(max_examples=60, deadline=None)
@given(
    writes=st.dictionaries(
        st.sampled_from([*DAC_ADDRESSES, 0xAF400, 0xAF408, 0xAF405, 0x0]),
        st.integers(min_value=-2, max_value=0x101),
        max_size=4,
    )
)
async def test_any_write_is_all_or_nothing(writes: dict[int, int]) -> None:
    regmap = PlantRegisterMap(quiet_plant())
    valid = all(a in DAC_ADDRESSES and 0 <= v <= 0xFF for a, v in writes.items())
    if valid:
        await regmap.write(writes)
        expected = tuple(writes.get(a, 0x80) for a in DAC_ADDRESSES)
    else:
        with pytest.raises(RegisterError):
            await regmap.write(writes)
        expected = (0x80, 0x80, 0x80)
    assert regmap.plant.dacs == expected
    assert await regmap.read(DAC_ADDRESSES) == bytes(expected)


DRIVE = {0xAF404: 0xC0, 0xAF406: 0xA0}
"""Base and shoulder driven up hard."""


async def test_watchdog_zeroes_the_drive_after_30_ms_of_plant_time_and_latches() -> None:
    regmap = PlantRegisterMap(quiet_plant((0.0, 20.0, 150.0)), lockstep_dt_s=0.01)
    plant = regmap.plant
    await regmap.exchange(DRIVE, ENCODERS)  # written at t = 0, then 10 ms pass
    assert (await regmap.read([*ENCODERS, STATUS_ADDRESS]))[-1] == 0  # 20 ms: still driving
    assert plant.dacs == (0xC0, 0xA0, 0x80)
    assert (await regmap.read([*ENCODERS, STATUS_ADDRESS]))[-1] == 1  # 30 ms: tripped
    assert plant.dacs == (0x80, 0x80, 0x80)
    assert regmap.watchdog.trips == 1
    # Latched: non-zero drive is ignored, the cycle still answers, time goes on.
    for _ in range(10):
        data = await regmap.exchange(DRIVE, [*ENCODERS, STATUS_ADDRESS, *DAC_ADDRESSES])
        assert data[-4:] == bytes([1, 0x80, 0x80, 0x80])
    assert regmap.watchdog.refused_writes == 10 and regmap.watchdog.trips == 1
    assert regmap.rejected == 0
    # The re-arm: that cycle's DACs are still ignored, the next cycle's drive again.
    data = await regmap.exchange({**DRIVE, STATUS_ADDRESS: 1}, [STATUS_ADDRESS, *DAC_ADDRESSES])
    assert data == bytes([0, 0x80, 0x80, 0x80])
    await regmap.exchange(DRIVE, ENCODERS)
    assert plant.dacs == (0xC0, 0xA0, 0x80)


async def test_watchdog_stays_armed_while_writes_come_every_period() -> None:
    regmap = PlantRegisterMap(quiet_plant((0.0, 20.0, 150.0)), lockstep_dt_s=0.01)
    for k in range(200):  # 2 s, a write every 10 ms (the controller's 100 Hz)
        data = await regmap.exchange({0xAF404: 0x80 + k % 40}, [*ENCODERS, STATUS_ADDRESS])
        assert data[-1] == 0
    assert regmap.watchdog.trips == 0 and regmap.plant.dacs[0] != 0x80


async def test_watchdog_on_a_plant_stepped_by_its_owner() -> None:
    """Real time: whoever steps the plant enforces the watchdog after every step."""
    watchdog = DriveWatchdog(0.05)
    plant = quiet_plant()
    regmap = PlantRegisterMap(plant, watchdog=watchdog)
    await regmap.write({0xAF404: 0xFF})
    trips = []
    for _ in range(100):
        plant.step(0.001)
        trip = enforce_watchdog(watchdog, plant)
        if trip is not None:
            trips.append(trip)
    assert len(trips) == 1
    assert trips[0].t_s == pytest.approx(0.05) and trips[0].dacs == (0xFF, 0x80, 0x80)
    assert trips[0].zeroed == ("base",)
    assert plant.dacs == (0x80, 0x80, 0x80)
    assert await regmap.read([STATUS_ADDRESS]) == b"\x01"


async def test_watchdog_fires_at_the_physics_step_not_at_the_next_cycle() -> None:
    regmap = PlantRegisterMap(quiet_plant((0.0, 20.0, 150.0)), lockstep_dt_s=0.025)
    await regmap.exchange(DRIVE, ENCODERS)  # written at t = 0; 25 ms pass
    assert regmap.watchdog.trips == 0
    await regmap.read(ENCODERS)  # to 50 ms: the drive was cut at 30 ms, inside this cycle
    reference = quiet_plant((0.0, 20.0, 150.0))
    reference.set_dacs((0xC0, 0xA0, 0x80))
    reference.step(0.03)
    reference.set_dacs((0x80, 0x80, 0x80))
    reference.step(0.02)
    assert regmap.plant.q_deg == pytest.approx(reference.q_deg, abs=1e-12)
