"""PlantRegisterMap: golden bytes, wrap-around, atomic refusal, lock-step time."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import RegisterError
from protocol.g64.registers import (
    DAC_ADDRESSES,
    ENCODER_ADDRESSES,
    LIMIT_SWITCH_ADDRESS,
    RegisterMap,
)
from sim.params import PlantParams
from sim.plant import Plant
from sim.registers import PlantRegisterMap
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
    data = await regmap.exchange({0xAF404: 0x50}, ENCODER_ADDRESSES[0])  # drive the base negative
    seen.append(int.from_bytes(data, "big"))
    for _ in range(20):
        seen.append(int.from_bytes(await regmap.read(ENCODER_ADDRESSES[0]), "big"))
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
