"""After a real collision stop (§9.6): back off along the path just followed, the look-up
tables restored, and hold for the planner's new locus; strays off course in free space are
not held, strays towards a BLOCKED unit are."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.obstacles import Cylinder
from protocol.messages import ArmMode, Collision, MoveFlags, State, Stop
from services.controller.safety import OffCourse
from services.controller.supervisor import STRAY_LOOKAHEAD_CYCLES
from sim.plant import Plant
from sim.truth import CollisionTruth
from tests.controller.helpers import (
    CPD,
    LockstepArm,
    lockstep,
    locus,
    make_config,
    open_rig,
    plant_params,
)

CAN = Cylinder((0.0, 310.0), 66.0, math.inf, name="beer-can")
"""In the way of the stretched arm's base sweep from 30° to 110° (it meets it near 65°)."""
SWEEP = ((30.0, 0.0, 180.0), (110.0, 0.0, 180.0))


def arm_against_the_can(**recovery: object) -> tuple[LockstepArm, CollisionTruth]:
    base = make_config()
    cfg = dataclasses.replace(base, recovery=dataclasses.replace(base.recovery, **recovery))
    truth = CollisionTruth([CAN], include_bench=False)
    plant = Plant(plant_params((0.0, 0.0, 180.0)), seed=7, truth=truth)
    return lockstep(cfg=cfg, plant=plant), truth


def modes(arm: LockstepArm) -> list[str]:
    """The modes STATE reported, each change once."""
    seen: list[str] = []
    for m in arm.of(State):
        if not seen or seen[-1] != m.mode:
            seen.append(m.mode)
    return seen


def test_a_collision_stop_backs_off_along_the_path_and_holds_there() -> None:
    arm, truth = arm_against_the_can()
    sup = arm.supervisor
    sup.strategic.note_change(1, 0, int(MoveFlags.CHANGE_LUT), 0.5, 0.0)  # a §7.3 change
    assert sup.accept_locus(locus(1, SWEEP, flags=[0, 1]))
    assert arm.run(8.0, until=lambda: bool(arm.of(Collision)))
    assert truth.contacts and sup.mode is ArmMode.STOPPED
    sup.collision_stop("peak detector: joint 0 level")  # the planner saw the same collision
    hit_q = np.array(arm.plant.q_deg)
    assert arm.run(4.0, until=lambda: sup.mode is ArmMode.HOLDING)
    arm.run(0.5)
    assert modes(arm)[-3:] == ["stopped", "backing-off", "holding"]
    assert sup.stats.recoveries == 1
    assert not sup.strategic.changes  # the look-up table selection restored
    # back at the last point the arm passed (30°), at least back_off_deg from the contact
    q = np.array(arm.plant.q_deg)
    assert np.abs(q - SWEEP[0]).max() < 1.0
    assert hit_q[0] - q[0] >= sup._cfg.recovery.back_off_deg
    assert truth.depth_mm == 0.0 and len(truth.contacts) == 1  # clear of it, no new contact
    # the zero-drive pause came first
    stopped = next(i for i, d in enumerate(arm.dacs_trace) if d == (0x80, 0x80, 0x80))
    pause = round(sup._cfg.recovery.pause_s / arm.period_s)
    assert set(arm.dacs_trace[stopped : stopped + pause - 1]) == {(0x80, 0x80, 0x80)}


def test_collisions_beyond_the_tasks_allowance_stay_stopped() -> None:
    arm, truth = arm_against_the_can(max_per_task=1)
    sup = arm.supervisor
    assert sup.accept_locus(locus(1, SWEEP))
    assert arm.run(10.0, until=lambda: sup.mode is ArmMode.HOLDING and sup.stats.recoveries == 1)
    assert sup.accept_locus(locus(2, SWEEP[1:]))  # the same task, into the can again
    assert arm.run(8.0, until=lambda: len(arm.of(Collision)) == 2)
    arm.run(1.0)
    assert sup.mode is ArmMode.STOPPED and sup.stats.recoveries == 1
    assert set(arm.dacs_trace[-50:]) == {(0x80, 0x80, 0x80)}


def test_a_link_stop_is_not_a_collision_and_does_not_back_off() -> None:
    arm = lockstep()
    sup = arm.supervisor
    assert sup.accept_locus(locus(1, SWEEP))
    arm.run(0.5)
    sup.stop("G64 link failing")
    arm.run(1.0)
    assert sup.mode is ArmMode.STOPPED and sup.stats.recoveries == 0


async def test_a_stop_from_the_planners_peak_detector_backs_off_too() -> None:
    async with open_rig() as rig:
        await rig.send_locus(locus(1, ((20.0, 0.0, 180.0), (120.0, 0.0, 180.0))))
        await rig.until(lambda: rig.plant.q_deg[0] > 30.0)
        await rig.planner.send("controller", Stop("peak detector: joint 0 level at t=1.0"))
        await rig.until(lambda: rig.app.supervisor.mode is ArmMode.BACKING_OFF)
        await rig.until(lambda: rig.app.supervisor.mode is ArmMode.HOLDING, wall_s=20)
        assert abs(rig.plant.q_deg[0] - 20.0) < 1.0


def test_a_stray_in_free_space_is_not_held_one_towards_a_blocked_unit_is() -> None:
    arm = lockstep()
    sup = arm.supervisor
    assert sup.accept_locus(locus(1, SWEEP))
    arm.run(0.3)
    counts = sup.counts.copy()
    rate = np.array([CPD[0] * 0.2, 0.0, 0.0])  # 20 deg/s of base
    off = OffCourse(15.0, 0, "1.5° off")
    assert sup._harmless_stray(off, counts, rate)
    assert not sup._harmless_stray(OffCourse(40.0, 0, "4° off"), counts, rate)  # past the cap
    assert not sup._harmless_stray(off, counts, np.zeros(3))  # stalled: a jam
    # vision's world: the units 50 ms ahead of the arm are BLOCKED
    grid = JointGrid(5.0)
    ahead = (counts + STRAY_LOOKAHEAD_CYCLES * rate) / CPD
    units = grid.empty()
    units[tuple(grid.nearest(ahead)[0])] = True
    sup.world.set_blocked(grid.step_deg, units)
    assert not sup._harmless_stray(off, counts, rate)
    # and a real can world leaves it free where the can is not
    sup.world.set_blocked(grid.step_deg, blocked_units([CAN], grid))
    assert sup._harmless_stray(off, counts, rate)


def test_a_back_off_that_cannot_get_back_stops_the_arm() -> None:
    """The way back is blocked too (here: the base jammed after the contact): a small error
    pushing against it would never trip §7.4b, so the back off has a deadline."""
    arm, _ = arm_against_the_can()
    sup = arm.supervisor
    assert sup.accept_locus(locus(1, SWEEP))
    assert arm.run(8.0, until=lambda: bool(arm.of(Collision)))
    arm.plant.jam(0)
    assert arm.run(2.0, until=lambda: sup.mode is ArmMode.BACKING_OFF)
    timeout_s = sup._cfg.recovery.timeout_s
    assert arm.run(timeout_s + 1.0, until=lambda: sup.mode is ArmMode.STOPPED)
    arm.run(0.5)
    assert sup.mode is ArmMode.STOPPED and set(arm.dacs_trace[-40:]) == {(0x80, 0x80, 0x80)}
