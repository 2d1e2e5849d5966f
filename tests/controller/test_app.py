"""The whole controller daemon over a memory bus against the in-process plant (lock-step)."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from cell.camera import CameraCalibration
from protocol.errors import RegisterError
from protocol.messages import (
    CONTENT_TRAJECTORY,
    EnvironmentChanged,
    LutChange,
    MoveFlags,
    NewDemand,
    RobotEntering,
    RobotLeaving,
    State,
    Stop,
    ViaPoint,
)
from protocol.transfer import TransferSender, encode_locus
from services.controller.app import LINK_OUTAGE_TO_STOP_S, RESUME_S, TRIPS_TO_STOP
from services.controller.calibration import CalibrationError
from sim.registers import PlantRegisterMap
from tests.controller.helpers import CPD, FIG_7_6, locus, make_config, open_rig

ZERO = (0x80, 0x80, 0x80)
AREA = CameraCalibration().work_area_contains


async def test_locus_by_transfer_is_followed_with_markers_and_state() -> None:
    async with open_rig() as rig:
        await rig.sim_sleep(0.1)
        await rig.send_locus(locus(11, FIG_7_6))
        await rig.until(lambda: any(s.path_id == 11 for s in rig.received(State)))
        state = next(s for s in rig.received(State) if s.path_id == 11)
        await rig.until(lambda: len(rig.received(ViaPoint)) == 3)
        vias = rig.received(ViaPoint)
        assert [(v.path_id, v.move) for v in vias] == [(11, 0), (11, 1), (11, 2)]
        demands = [d for d in rig.received(NewDemand) if d.path_id == 11]
        assert [d.move for d in demands] == [0, 1, 2]
        # The STATE with the new path id went out in the cycle the locus was accepted.
        assert abs(state.t - demands[0].t) < 1e-9 and state.mode == "following"
        final = np.rint(np.multiply(vias[-1].q_deg, CPD)) - np.rint(np.multiply(FIG_7_6[-1], CPD))
        assert np.max(np.abs(final)) <= 4


async def test_broken_transfer_changes_nothing() -> None:
    async with open_rig() as rig:
        await rig.sim_sleep(0.1)
        msgs = TransferSender(first_id=50).messages(
            CONTENT_TRAJECTORY, encode_locus(locus(7, FIG_7_6)), 16
        )
        assert len(msgs) > 3
        for m in msgs[:-2] + msgs[-1:]:  # one chunk lost
            await rig.planner.send("controller", m)
        await rig.sim_sleep(0.3)
        assert rig.app.supervisor.path_id == 0
        assert not rig.received(NewDemand)
        assert rig.app.receiver.stats.dropped >= 1
        # and the daemon still takes the next, intact transfer
        await rig.send_locus(locus(8, ((10.0, 0.0, 180.0),)))
        await rig.until(lambda: any(v.path_id == 8 for v in rig.received(ViaPoint)))


async def test_shutdown_leaves_every_dac_at_zero_drive() -> None:
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((120.0, 60.0, 120.0),)))
        await rig.sim_sleep(0.3)
        assert rig.plant.dacs != ZERO  # moving at full drive
    assert rig.plant.dacs == ZERO


async def test_shutdown_parks_the_arm_first_then_zeroes_the_dacs() -> None:
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((-40.0, 30.0, 120.0),)))
        await rig.until(lambda: any(v.path_id == 1 for v in rig.received(ViaPoint)))
        assert await rig.app.park_for_shutdown()
        park = np.rint(np.multiply((0, 0, 180), CPD))
        park_error = np.rint(np.multiply(rig.plant.q_deg, CPD)) - park
        assert np.max(np.abs(park_error)) <= 80
        assert rig.app.supervisor.mode.value == "parked"
    assert rig.plant.dacs == ZERO


async def test_shutdown_does_not_park_across_the_camera_area() -> None:
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((90.0, 30.0, 120.0),)))  # over the bench, under the camera
        await rig.until(lambda: any(v.path_id == 1 for v in rig.received(ViaPoint)))
        assert not await rig.app.park_for_shutdown()
        assert rig.app.supervisor.mode.value == "holding"
    assert rig.plant.dacs == ZERO


class FailingMap:
    """A register map whose bus cycles raise an unexpected error after `after` cycles."""

    def __init__(self, inner: object, after: int) -> None:
        self.inner, self.after, self.cycles = inner, after, 0

    async def exchange(self, values: dict[int, int], addresses: list[int]) -> bytes:
        self.cycles += 1
        if self.cycles > self.after:
            raise ZeroDivisionError("a bug in a backend")
        return await self.inner.exchange(values, addresses)  # type: ignore[attr-defined]

    async def write(self, values: dict[int, int]) -> None:
        await self.inner.write(values)  # type: ignore[attr-defined]


async def test_unhandled_fault_zeroes_the_dacs() -> None:
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((120.0, 0.0, 180.0),)))
        await rig.sim_sleep(0.3)
        assert rig.plant.dacs != ZERO
        failing = FailingMap(rig.app.arm.regmap, after=0)
        rig.app.arm.regmap = failing  # type: ignore[assignment]
        app_task = next(t for t in asyncio.all_tasks() if t.get_name() == "test.controller")
        with pytest.raises(BaseExceptionGroup) as info:
            async with asyncio.timeout(10):
                await app_task
        assert info.group_contains(ZeroDivisionError)
        assert rig.plant.dacs == ZERO
        assert rig.app.supervisor.mode.value == "fault"


async def test_a_bus_hiccup_costs_its_cycles_and_a_lasting_outage_stops_the_arm() -> None:
    """Five failed cycles (50 ms: a loaded machine's late replies) are counted and the arm
    goes on to its goal; cycles failing for longer than LINK_OUTAGE_TO_STOP_S stop it (zero
    drive) until a new locus (or RESUME_S of healthy cycles), and the daemon keeps running."""

    class Refusing(FailingMap):
        async def exchange(self, values: dict[int, int], addresses: list[int]) -> bytes:
            self.cycles += 1
            if self.cycles <= self.after:
                raise RegisterError("bus error")
            return await self.inner.exchange(values, addresses)  # type: ignore[attr-defined]

    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((120.0, 0.0, 180.0),)))
        await rig.sim_sleep(0.3)
        plant_map = rig.app.arm.regmap
        rig.app.arm.regmap = Refusing(plant_map, after=5)  # type: ignore[assignment]
        await rig.until(lambda: any(v.path_id == 1 for v in rig.received(ViaPoint)), wall_s=20)
        assert rig.app.stats.link_failures == 5 and rig.app.supervisor.stats.stops == 0
        await rig.until(
            lambda: any(isinstance(s, State) and s.missed_cycles == 5 for s in rig.received(State))
        )
        await rig.send_locus(locus(2, ((0.0, 0.0, 180.0),)))
        await rig.sim_sleep(0.3)
        outage = round(1.5 * LINK_OUTAGE_TO_STOP_S * rig.app.cfg.servo.rate_hz)
        rig.app.arm.regmap = Refusing(plant_map, after=outage)  # type: ignore[assignment]
        await rig.until(
            lambda: rig.app.supervisor.mode.value == "stopped" and rig.plant.dacs == ZERO,
            wall_s=20,
        )
        await rig.send_locus(locus(3, ((30.0, 0.0, 180.0),)))
        await rig.until(lambda: any(v.path_id == 3 for v in rig.received(ViaPoint)), wall_s=20)


class LosingWrites:
    """A register map that loses the DAC writes of its next `lose` bus cycles (reads arrive)."""

    def __init__(self, inner: PlantRegisterMap, lose: int) -> None:
        self.inner, self.lose = inner, lose

    def _lost(self, values: dict[int, int]) -> bool:
        if self.lose > 0 and values:
            self.lose -= 1
            return True
        return False

    async def write(self, values: dict[int, int]) -> None:
        if not self._lost(values):
            await self.inner.write(values)

    async def exchange(self, values: dict[int, int], addresses: list[int]) -> bytes:
        return await self.inner.exchange({} if self._lost(values) else values, addresses)


async def test_a_watchdog_trip_is_re_armed_and_repeated_trips_stop_the_arm() -> None:
    """The DAC writes of five bus cycles lost (each servo period is two: the read re-asserts
    the drive, then the new drive is written): the plant's watchdog cuts the drive 30 ms
    after the last write that arrived; the controller sees the latch in that reading, counts
    the trip, re-arms at once and goes on from the fresh reading to its goal.  Trips that
    keep coming (TRIPS_TO_STOP within TRIP_WINDOW_S) stop the arm; once the link has been
    healthy for RESUME_S it holds again (or a new locus moves it)."""
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((120.0, 60.0, 120.0),)))
        await rig.sim_sleep(0.3)
        assert rig.plant.dacs != ZERO  # moving at full drive
        plant_map = rig.app.arm.regmap
        assert isinstance(plant_map, PlantRegisterMap)
        watchdog = plant_map.watchdog
        losing = LosingWrites(plant_map, lose=5)
        rig.app.arm.regmap = losing  # type: ignore[assignment]
        await rig.until(lambda: rig.app.stats.watchdog_trips == 1, wall_s=10)
        await rig.until(lambda: not watchdog.tripped)
        await rig.until(lambda: any(v.path_id == 1 for v in rig.received(ViaPoint)), wall_s=20)
        assert rig.app.supervisor.stats.stops == 0 and watchdog.trips == 1
        assert any(isinstance(s, State) and s.watchdog_trips == 1 for s in rig.received(State))
        # Trips in a row: the link is not healthy.
        await rig.send_locus(locus(2, ((-120.0, 60.0, 120.0),)))
        await rig.sim_sleep(0.3)
        for n in range(2, TRIPS_TO_STOP + 2):  # trip 1 is out of the window by now
            await rig.until(lambda: rig.plant.dacs != ZERO)  # driving again after the re-arm
            losing.lose = 5
            await rig.until(lambda n=n: rig.app.stats.watchdog_trips == n, wall_s=10)  # type: ignore[misc]
        await rig.until(lambda: rig.app.supervisor.mode.value == "stopped")
        stopped_t = rig.plant.t_s
        await rig.sim_sleep(0.2)
        assert rig.plant.dacs == ZERO and not watchdog.tripped
        # The link is healthy again: after RESUME_S the arm holds where it is, for the
        # planner to re-plan from (no person needed), not before.
        await rig.until(lambda: rig.app.supervisor.mode.value == "holding", wall_s=20)
        assert rig.plant.t_s - stopped_t >= RESUME_S - 0.05
        assert any(isinstance(s, State) and s.mode == "holding" for s in rig.received(State))
        # A new locus moves the arm again.
        await rig.send_locus(locus(3, ((30.0, 0.0, 180.0),)))
        await rig.until(lambda: any(v.path_id == 3 for v in rig.received(ViaPoint)), wall_s=20)


async def test_stop_from_the_planner_zeroes_the_drive() -> None:
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((120.0, 0.0, 180.0),)))
        await rig.sim_sleep(0.3)
        await rig.planner.send("controller", Stop("peak detector: collision"))
        await rig.until(lambda: rig.app.supervisor.mode.value == "stopped")
        await rig.sim_sleep(0.05)
        assert rig.plant.dacs == ZERO


async def test_environment_changed_keeps_the_arm_out_of_the_area_until_a_new_locus() -> None:
    start = (-20.0, 0.0, 180.0)
    goal = (90.0, 0.0, 180.0)
    async with open_rig(start_deg=start) as rig:
        await rig.send_locus(locus(1, (goal,)))
        await rig.sim_sleep(0.15)
        assert not AREA(np.array(rig.plant.q_deg))[0]
        await rig.vision.send("controller", EnvironmentChanged(1, "appeared", 0.0))
        await rig.until(lambda: rig.app.supervisor.mode.value == "holding")
        await rig.sim_sleep(1.5)
        n_before = len(rig.q_trace)
        assert not np.any(AREA(np.array(rig.q_trace)))
        assert rig.plant.q_deg[0] > 5.0  # it did move towards the area, and stopped short
        await rig.send_locus(locus(2, (goal,)))
        await rig.until(lambda: any(v.path_id == 2 for v in rig.received(ViaPoint)))
        assert np.any(AREA(np.array(rig.q_trace[n_before:])))
        entering = rig.received(RobotEntering)
        assert len(entering) == 1 and not AREA(np.array(entering[0].q_deg))[0]


async def test_robot_entering_before_and_leaving_after_the_area() -> None:
    async with open_rig(start_deg=(-20.0, 0.0, 180.0)) as rig:
        await rig.send_locus(locus(1, ((90.0, 0.0, 180.0), (-20.0, 0.0, 180.0))))
        await rig.until(lambda: len(rig.received(ViaPoint)) == 2)
        await rig.sim_sleep(0.1)
        kinds = [
            type(e.message)
            for e in rig.inbox
            if isinstance(e.message, RobotEntering | RobotLeaving)
        ]
        assert kinds == [RobotEntering, RobotLeaving]
        entering, leaving = rig.received(RobotEntering)[0], rig.received(RobotLeaving)[0]
        assert not AREA(np.array(entering.q_deg))[0]  # announced before the arm got there
        assert not AREA(np.array(leaving.q_deg))[0]  # and the all-out only once it had left
        assert all(
            e.key.recipient == "vision" for e in rig.inbox if isinstance(e.message, RobotEntering)
        )
        inside = AREA(np.array(rig.q_trace))
        assert inside.any() and not inside[-1]


async def test_planner_lost_mid_path_finishes_the_move_and_holds() -> None:
    async with open_rig() as rig:
        token = rig.planner.announce()
        await token.__aenter__()
        await rig.sim_sleep(0.05)
        await rig.send_locus(locus(3, ((60.0, 0.0, 180.0), (60.0, 40.0, 180.0), (0.0, 0.0, 180.0))))
        await rig.sim_sleep(0.2)
        await token.__aexit__(None, None, None)
        await rig.until(lambda: rig.app.supervisor.mode.value == "holding")
        await rig.sim_sleep(1.0)
        vias = rig.received(ViaPoint)
        assert [v.move for v in vias] == [0]
        assert abs(rig.plant.q_deg[0] - 60.0) < 0.1 and abs(rig.plant.q_deg[1]) < 0.2


async def test_bad_lut_change_is_counted_and_ignored() -> None:
    async with open_rig() as rig:
        await rig.planner.send("controller", LutChange(move=0, flags=MoveFlags.CHANGE_LUT, joint=7))
        await rig.planner.send(
            "controller", LutChange(move=0, flags=MoveFlags.CHANGE_LUT, joint=0, gain=0.5)
        )
        await rig.until(lambda: rig.app.supervisor.stats.lut_changes == 1)
        # joint 7 is no joint: refused by the wire's bounds (protocol/bounds.py) at decode
        assert rig.app.bus.stats.reasons == {"undecodable": 1}
        assert rig.app.supervisor.strategic.changes == {(0, 0): (0x80, 0.5, 0.0)}


async def test_idle_task_swings_the_waist_and_resumes_after_a_path() -> None:
    cfg = make_config(idle=True)
    async with open_rig(cfg) as rig:
        await rig.sim_sleep(3.0)
        q = np.array(rig.q_trace)
        assert q[:, 0].min() < -25.0 and q[:, 0].max() > 25.0 and np.all(np.abs(q[:, 0]) < 31.0)
        assert set(rig.modes) == {"idle-task"}
        # the goal is outside the idle range: back along the path to its first point
        await rig.send_locus(locus(4, ((0.0, 45.0, 120.0), (60.0, 60.0, 150.0))))
        await rig.until(lambda: len(rig.received(ViaPoint)) == 2)
        n = len(rig.q_trace)
        await rig.sim_sleep(4.0)
        assert rig.modes[-1] == "idle-task"
        back = np.array(rig.q_trace[n:])
        assert np.any(np.abs(back - (0.0, 45.0, 120.0)).max(axis=1) < 1.0)  # retraced the path
        assert np.abs(back[-1, 1:] - (0.0, 180.0)).max() < 1.0  # and swings the waist again


async def test_after_a_repeated_task_the_arm_retraces_every_locus_back_to_the_idle_task() -> None:
    """A task's repetition starts at its goal, far from the idle task: the way back is
    the trail through both loci (as in the whole cell, the second locus arrives while the
    arm has begun to retrace the first), not a straight move across the bench — which
    would have crossed a can standing at base 107° in the two-obstacle scenario."""
    cfg = make_config(idle=True)
    there = ((30.0, 5.0, 100.0), (90.0, 5.0, 100.0), (150.0, 5.0, 100.0))
    again = ((90.0, 5.0, 100.0), (30.0, 5.0, 100.0), (90.0, 5.0, 100.0), (150.0, 5.0, 100.0))
    async with open_rig(cfg) as rig:
        await rig.sim_sleep(1.0)
        await rig.send_locus(locus(4, there))
        await rig.until(lambda: any(v.path_id == 4 and v.move == 2 for v in rig.received(ViaPoint)))
        await rig.send_locus(locus(5, again))
        await rig.until(lambda: any(v.path_id == 5 and v.move == 3 for v in rig.received(ViaPoint)))
        n = len(rig.q_trace)
        await rig.until(lambda: rig.q_trace[-1][0] < 25.0, wall_s=60.0)
        await rig.sim_sleep(2.0)
        back = np.array(rig.q_trace[n:])
        crossing = back[(back[:, 0] > 35.0) & (back[:, 0] < 145.0)]
        assert crossing.size and np.abs(crossing[:, 1:] - (5.0, 100.0)).max() < 3.0
        assert rig.modes[-1] == "idle-task"
        assert np.abs(back[-1, 1:] - (0.0, 180.0)).max() < 1.0  # swinging the waist again


async def test_a_locus_taken_on_the_way_to_park_returns_by_finishing_that_move() -> None:
    """After calibration the arm drives straight to park; a task planned from where it is
    then starts outside the idle range.  The way back retraces to that point and finishes
    the straight move to park (the way it was already going), then the idle task."""
    cfg = make_config(idle=True, park=True)
    async with open_rig(cfg, start_deg=(120.0, 70.0, 180.0)) as rig:
        await rig.until(lambda: bool(rig.q_trace) and rig.q_trace[-1][0] < 110.0)  # parking
        await rig.send_locus(locus(7, ((100.0, 40.0, 150.0), (150.0, 5.0, 100.0))))
        await rig.until(lambda: any(v.path_id == 7 and v.move == 1 for v in rig.received(ViaPoint)))
        n = len(rig.received(NewDemand))
        await rig.until(lambda: any(_swing(d) for d in rig.received(NewDemand)[n:]))
        assert np.abs(np.array(rig.q_trace[-1])[1:] - (0.0, 180.0)).max() < 2.0


def _swing(demand: object) -> bool:
    """A NEW-DEMAND of the idle task's waist swing (path 0, the idle pose)."""
    assert isinstance(demand, NewDemand)
    return demand.path_id == 0 and demand.target_deg in ((-30.0, 0.0, 180.0), (30.0, 0.0, 180.0))


async def test_no_straight_move_into_the_idle_task_across_the_camera_area() -> None:
    """An arm that starts far outside the idle region (no calibration, no park) has no
    known way into the idle task: a straight move would sweep the camera's area, where
    obstacles stand, so it holds where it is."""
    async with open_rig(make_config(idle=True), start_deg=(150.0, 5.0, 100.0)) as rig:
        await rig.sim_sleep(2.0)
        assert set(rig.modes) == {"holding"}
        assert np.abs(np.array(rig.q_trace)[:, 0] - 150.0).max() < 1.0
        assert not rig.received(NewDemand)


async def test_calibration_against_the_limit_switches_then_park() -> None:
    cfg = make_config(calibrate=True, park=True)
    cfg = dataclasses.replace(
        cfg, calibration=dataclasses.replace(cfg.calibration, speed_deg_s=40.0)
    )
    async with open_rig(cfg, start_deg=(100.0, 70.0, 165.0), random_zero=True) as rig:
        sup = rig.app.supervisor
        await rig.until(lambda: sup.mode.value == "parked", wall_s=60)
        true_counts = np.rint(np.multiply(rig.plant.q_deg, CPD))
        assert np.max(np.abs(sup.counts - true_counts)) <= 2  # the encoder zero is right
        assert np.max(np.abs(np.subtract(rig.plant.q_deg, (0.0, 0.0, 180.0))) * CPD) <= 6
        q = np.array(rig.q_trace)
        # the safe order: shoulder up first, then the elbow, then the base (§3.6)
        first_up = [
            int(np.argmax(q[:, j] > lim - 0.5)) for j, lim in enumerate((150.0, 110.0, 180.0))
        ]
        assert 0 < first_up[1] < first_up[2] < first_up[0]


async def test_calibration_stall_faults_and_zeroes_the_dacs() -> None:
    """A jammed shoulder never reaches its switch: the §7.4b rule ends the calibration at once."""
    cfg = make_config(calibrate=True, park=True)
    async with open_rig(cfg, random_zero=True, setup=lambda p: p.jam(1), wait_ready=False) as rig:
        app_task = next(t for t in asyncio.all_tasks() if t.get_name() == "test.controller")
        with pytest.raises(BaseExceptionGroup) as info:
            async with asyncio.timeout(20):
                await app_task
        assert info.group_contains(CalibrationError)
        assert rig.plant.t_s < 2.0  # stopped within the rule's readings, not after 320° of travel
        assert rig.plant.dacs == ZERO
        assert rig.app.supervisor.mode.value == "fault"


async def test_telemetry_rate_and_a_full_outbox_drops_telemetry_first() -> None:
    cfg = make_config()
    async with open_rig(cfg) as rig:
        await rig.sim_sleep(0.1)
        n0, t0 = len(rig.received(State)), rig.t_s
        await rig.sim_sleep(2.0)
        rate = (len(rig.received(State)) - n0) / (rig.t_s - t0)
        assert 10.0 <= rate <= 20.0  # ~15 Hz
    app = rig.app
    # The outbox is bounded: when it is full, STATE is what gives way, never a marker.
    while not app.outbox.empty():
        app.outbox.get_nowait()
    state = State(0.0, (0.0, 0.0, 180.0), (0.0, 0.0, 180.0), ZERO, "holding", 0, 0)
    for _ in range(cfg.telemetry.outbox_size):
        app.outbox.put_nowait(state)
    dropped = app.stats.outbox_dropped
    app._emit(state)  # telemetry into a full queue: dropped
    via = ViaPoint(1, 0, MoveFlags.VITAL, (0.0, 0.0, 180.0), 0.0)
    app._emit(via)  # a marker: the oldest entry goes instead
    assert app.stats.outbox_dropped == dropped + 2
    items = [app.outbox.get_nowait() for _ in range(app.outbox.qsize())]
    assert len(items) == cfg.telemetry.outbox_size and items[-1] is via


async def test_the_boards_party_gone_stops_the_arm_at_once_and_its_return_holds_it() -> None:
    """The G64 board served over the network (the sim daemon): its liveliness token goes (the
    sim killed, its link lost) — the arm stops then, not after LINK_OUTAGE_TO_STOP_S of
    failed cycles.  Here the map still answers (only the token went), so the link is healthy
    and after RESUME_S the arm holds again, for the planner to re-plan from."""
    async with open_rig(remote_board=True) as rig:
        await rig.send_locus(locus(1, ((120.0, 0.0, 180.0),)))
        await rig.until(lambda: rig.plant.q_deg[0] > 10.0)
        assert rig.board_token is not None
        cycles = rig.app.stats.cycles
        await rig.board_token.aclose()
        await rig.until(lambda: rig.app.supervisor.mode.value == "stopped")
        assert rig.app.stats.link_failures == 0  # stopped on the token, not on failed cycles
        assert rig.app.stats.cycles - cycles < LINK_OUTAGE_TO_STOP_S * rig.app.cfg.servo.rate_hz
        await rig.until(lambda: rig.app.supervisor.mode.value == "holding", wall_s=20)
