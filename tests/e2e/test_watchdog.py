"""The drive-side watchdog on real processes: a controller killed mid-motion leaves no drive on.

Before the watchdog, `kill -9` of the controller left the DACs at their last values and the
sim's arm drove on until it hit something.  Now the sim's register map zeroes the drive
30 ms of simulated time after the last DAC write, tells the operator (SIM-EVENT
"watchdog-tripped"), and the arm comes to rest without a contact; a restarted controller
re-arms the latch and works on.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

from cell.robot import counts_to_deg
from protocol.codes import Code
from protocol.g64 import G64Arm, RemoteRegisterMap
from protocol.g64.registers import DAC_ZERO
from protocol.messages import Message, SimEvent, State
from protocol.runtime import open_bus
from services.cellup.runner import Cell, CellOptions, operator_config
from sim.scenario import load_scenario
from tests.e2e.conftest import FAST_START, SHORT_DEMO, next_message

pytestmark = [pytest.mark.slow, pytest.mark.timeout(110)]

TASK = load_scenario(SHORT_DEMO).task_messages[0][1]
SAMPLES = 30
"""Encoder readings after the trip, one per MOTOR-CURRENTS batch (50 ms of sim time): 1.5 s."""


def driving_hard(msg: Message) -> bool:
    """A STATE of the controller following a path with a DAC far from zero drive."""
    return (
        isinstance(msg, State)
        and msg.path_id > 0
        and msg.mode == "following"
        and max(abs(d - DAC_ZERO) for d in msg.dacs) >= 40
    )


async def test_controller_killed_mid_motion_the_drive_watchdog_stops_the_arm() -> None:
    async with Cell(CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="e2e-dog")) as cell:
        assert cell.bus is not None
        async with cell.messages(Code.STATE, Code.SIM_EVENT, Code.MOTOR_CURRENTS) as queue:
            assert (await cell.request_task(TASK)).ok
            moving = await next_message(queue, driving_hard, 30, "the arm driven along a path")
            assert isinstance(moving, State)
            cell.kill("controller", signal.SIGKILL, restart=False)  # the test restarts it
            trip = await next_message(
                queue,
                lambda m: (
                    isinstance(m, SimEvent) and m.kind == "watchdog-tripped" and m.t >= moving.t
                ),
                10,
                "the sim's watchdog-tripped event after the kill",
            )
            assert isinstance(trip, SimEvent) and trip.detail["zeroed"], trip  # it cut drive
            # Ground truth: the plant's encoders, read as the hardware shows them (reads do
            # not feed the watchdog), once per motor-current batch the sim sends.
            counts = []
            # The router admits G64 requests only from the controller: read as the (dead)
            # controller, with its credentials from the cell's users file.
            async with (
                open_bus(operator_config(cell.command), "controller") as bus,
                RemoteRegisterMap(bus, server_party="sim", timeout_s=2.0) as regmap,
            ):
                arm = G64Arm(regmap)
                for _ in range(SAMPLES):
                    await next_message(
                        queue, lambda m: m.code is Code.MOTOR_CURRENTS, 10, "motor currents"
                    )
                    reading = await arm.cycle(None)
                    assert reading.watchdog_tripped  # latched: nobody has re-armed it
                    counts.append(reading.counts)
                # A new controller finds the latch, re-arms it with zero drive and carries on
                # with its idle task: the base, held still by friction at zero drive, moves.
                base = reading.counts[0]
                await cell.start_daemon("controller")
                for _ in range(SAMPLES * 10):
                    await next_message(
                        queue, lambda m: m.code is Code.MOTOR_CURRENTS, 10, "motor currents"
                    )
                    if (await arm.cycle(None)).counts[0] != base:
                        break
                else:
                    raise AssertionError("the restarted controller never moved the base")
        report = cell.report()
    assert report["collisions"] == [], f"the arm hit something: {report['collisions']}"
    assert {"t": trip.t, **trip.detail} in report["watchdog_trips"]
    # Signed 16-bit counts are degrees × counts/degree here (the short demo's zero is 0°).
    q_deg = counts_to_deg(
        np.where(np.array(counts) >= 1 << 15, np.array(counts) - (1 << 16), counts)
    )
    rate_deg_s = np.abs(np.diff(q_deg, axis=0)) / 0.05
    # Soon at rest: base and elbow held by their static friction; the shoulder only creeps
    # on its balance spring (sim/PLANT.md: zero drive is not a brake for it).
    settled = rate_deg_s[SAMPLES // 2 :]
    assert settled[:, 0].max() == 0.0 and settled[:, 2].max() == 0.0, rate_deg_s
    assert settled[:, 1].max() < 5.0, rate_deg_s
    coast_deg = np.abs(q_deg[-1] - np.asarray(moving.q_deg))
    assert coast_deg.max() < 15.0, (moving.q_deg, q_deg[-1])
