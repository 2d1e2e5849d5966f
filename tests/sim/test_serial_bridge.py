"""The serial G64 bridge emulation: a real pty cable, the protocol's serial transport, the plant."""

from __future__ import annotations

import asyncio
import os
import stat

import pytest

from protocol.errors import RegisterError
from protocol.g64 import G64Arm, open_register_map
from protocol.g64.registers import ENCODER_ADDRESSES
from sim.registers import PlantRegisterMap
from sim.serial_bridge import SerialBridge
from tests.sim.helpers import ENCODERS, quiet_plant


async def test_bridge_serves_the_plant_over_a_pty_and_survives_bad_cycles() -> None:
    plant = quiet_plant((10.0, 0.0, 180.0))
    async with SerialBridge(PlantRegisterMap(plant, lockstep_dt_s=0.01)) as bridge:
        path = bridge.device_path
        assert stat.S_ISCHR(os.stat(path).st_mode) and path.startswith("/dev/pts/")
        async with open_register_map(f"serial://{path}?baud=115200", timeout_s=1.0) as regmap:
            data = await regmap.exchange({0xAF406: 0x80}, ENCODERS)
            assert int.from_bytes(data[0:2], "big") == plant.encoder_counts[0] == 800
            assert data == await PlantRegisterMap(plant).read(ENCODERS)
            assert plant.t_s == pytest.approx(0.01)  # lock-step: one period per encoder cycle
            await regmap.write({0xAF404: 0x90})
            assert plant.dacs == (0x90, 0x80, 0x80)

            with pytest.raises(RegisterError, match="not writable"):
                await regmap.write({0xAF400: 1, 0xAF406: 0x99})
            assert plant.dacs == (0x90, 0x80, 0x80)  # nothing applied
            with pytest.raises(RegisterError, match="not readable"):
                await regmap.read([0xAF405])
            assert bridge.bus is not None and bridge.bus.stats.rejected == 2

            arm = G64Arm(regmap)  # the bridge is still serving after the refusals
            reading = await arm.cycle((0x80, 0x80, 0x80))
            assert reading.counts == plant.encoder_counts and reading.limits == (False, False, True)
    assert bridge.dropped_bytes == 0 and bridge.pumped_bytes > 0
    with pytest.raises(RuntimeError):
        _ = bridge.device_path


async def test_a_plain_device_path_reaches_the_bridge() -> None:
    """`--g64 /dev/pts/N?baud=…&server=sim`: the device path alone, the options beside it."""
    plant = quiet_plant((10.0, 0.0, 180.0))
    async with SerialBridge(PlantRegisterMap(plant)) as bridge:
        url = f"{bridge.device_path}?baud=115200&server=sim"
        async with open_register_map(url, timeout_s=1.0) as regmap:
            reading = await G64Arm(regmap).cycle((0x80, 0x80, 0x80))
            assert reading.counts == plant.encoder_counts


async def test_closed_loop_through_the_bridge_moves_the_plant_to_a_target() -> None:
    """A proportional servo over the pty: the base reaches 20° in lock-step simulated time."""
    plant = quiet_plant((0.0, 0.0, 180.0))
    async with SerialBridge(PlantRegisterMap(plant, lockstep_dt_s=0.01)) as bridge:
        async with open_register_map(f"serial://{bridge.device_path}", timeout_s=1.0) as regmap:
            arm = G64Arm(regmap)
            target_counts = 20 * 80
            dacs = (0x80, 0x80, 0x80)
            for _ in range(300):
                reading = await arm.cycle(dacs)
                error = target_counts - reading.counts[0]
                if abs(error) <= 4 and abs(plant.qd_deg_s[0]) < 0.5:
                    break
                drive = max(-127, min(127, round(0.2 * error)))
                dacs = (0x80 + drive, 0x80, 0x80)
            await arm.cycle((0x80, 0x80, 0x80))
    assert plant.q_deg[0] == pytest.approx(20.0, abs=0.1)


async def test_the_bridge_serves_the_watchdogged_map() -> None:
    """Reads without DAC writes over the line: the drive is cut after 30 ms, latched, re-armed."""
    plant = quiet_plant((0.0, 20.0, 150.0))
    async with SerialBridge(PlantRegisterMap(plant, lockstep_dt_s=0.01)) as bridge:
        async with open_register_map(f"serial://{bridge.device_path}", timeout_s=1.0) as regmap:
            arm = G64Arm(regmap)
            assert not (await arm.cycle((0xC0, 0x80, 0x80))).watchdog_tripped
            tripped = [(await arm.cycle(None)).watchdog_tripped for _ in range(3)]
            assert tripped == [False, True, True] and plant.dacs == (0x80, 0x80, 0x80)
            assert (await arm.cycle((0xC0, 0x80, 0x80))).watchdog_tripped  # drive refused
            assert plant.dacs == (0x80, 0x80, 0x80)
            await arm.write_dacs((0x80, 0x80, 0x80), rearm=True)
            assert not (await arm.cycle((0xC0, 0x80, 0x80))).watchdog_tripped
            assert plant.dacs == (0xC0, 0x80, 0x80)


async def test_line_rate_is_modelled() -> None:
    plant = quiet_plant()
    async with SerialBridge(PlantRegisterMap(plant), line_baud=9600) as bridge:
        async with open_register_map(f"serial://{bridge.device_path}", timeout_s=2.0) as regmap:
            await regmap.read(ENCODERS)  # warm up
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            for _ in range(5):
                await regmap.read(ENCODERS)
            per_cycle_s = (loop.time() - t0) / 5
    # a request and a reply are each a few dozen bytes: several ms at 960 bytes/s
    assert per_cycle_s > 0.02


def test_bad_line_rate() -> None:
    with pytest.raises(ValueError):
        SerialBridge(PlantRegisterMap(quiet_plant()), line_baud=0)


async def test_controller_can_close_and_reopen_its_end() -> None:
    plant = quiet_plant((10.0, 0.0, 180.0))
    async with SerialBridge(PlantRegisterMap(plant)) as bridge:
        for _ in range(3):
            async with open_register_map(f"serial://{bridge.device_path}", timeout_s=1.0) as regmap:
                data = await regmap.read(ENCODER_ADDRESSES[0])
                assert int.from_bytes(data, "big") == 800
