"""The controller refuses to move on nonsense: implausible encoders, a locus through the world,
an arm off its segment, a flapping camera-area announcement; the state machine's table."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.camera import CameraCalibration
from cell.collision import clearance_mm
from cell.cspace import blocked_units
from cell.grid import DEFAULT_GRID
from cell.obstacles import Cylinder
from cell.robot import elbow_and_foretip
from protocol.messages import (
    CONTENT_BLOCKED,
    ArmMode,
    Collision,
    Message,
    NewDemand,
    RobotEntering,
    RobotLeaving,
    ViaPoint,
)
from protocol.transfer import encode_blocked
from services.controller.area import AreaWatch
from services.controller.config import ControllerConfig
from services.controller.locus_check import LocusCheck
from services.controller.safety import FollowingGuard, displacement_bound_mm, skin_deg
from services.controller.supervisor import TRANSITIONS, Supervisor, TransitionNotAllowed
from tests.controller.helpers import CPD, lockstep, locus, make_config, open_rig

ZERO = (0x80, 0x80, 0x80)
CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="beer-can")
"""The beer can of the demonstration, under the camera at base 90°."""
BESIDE_CAN = (60.0, -10.0, 140.0)
THROUGH_CAN = (120.0, -10.0, 140.0)  # the straight way passes base 90°, into the can
ABOVE_CAN = ((60.0, 20.0, 150.0), (120.0, 20.0, 150.0))


@pytest.fixture(scope="module")
def can_units() -> np.ndarray:
    return blocked_units([CAN], DEFAULT_GRID)


# ---------------------------------------------------------------- implausible encoders


def test_implausible_counts_are_a_fault_not_a_position() -> None:
    arm = lockstep((0.0, 0.0, 180.0))
    arm.run(0.1)
    sup = arm.supervisor
    nonsense = np.rint(np.multiply((0.0, 0.0, 303.0), CPD)).astype(np.int64)  # the elbow at 303°
    assert sup.cycle(nonsense, 0.01) == ZERO
    assert sup.mode is ArmMode.FAULT and sup.stats.encoder_faults == 1
    assert sup.dacs == ZERO
    # for good: sensible readings again do not make it drive, and no locus is taken
    arm.run(0.2)
    assert set(arm.dacs_trace[-20:]) == {ZERO}
    assert not sup.accept_locus(locus(1, ((10.0, 0.0, 180.0),)))
    assert sup.mode is ArmMode.FAULT


def test_readings_just_past_the_limits_are_plausible() -> None:
    arm = lockstep((0.0, 0.0, 180.0))
    sup = arm.supervisor
    past = np.rint(np.multiply((152.0, -33.0, 183.0), CPD)).astype(np.int64)  # at the end stops
    sup.cycle(past, 0.01)
    assert sup.mode is not ArmMode.FAULT


async def test_no_calibrate_with_a_random_encoder_zero_is_refused() -> None:
    """The counters power up anywhere (seed 3: the elbow reads 327°): without calibration
    the controller says why and never drives (on main it drove the arm into the bench)."""
    async with open_rig(make_config(idle=True, park=True), random_zero=True) as rig:
        sup = rig.app.supervisor
        assert sup.mode is ArmMode.FAULT and sup.stats.encoder_faults == 1
        start = rig.plant.q_deg
        await rig.sim_sleep(0.5)
        await rig.send_locus(locus(1, ((10.0, 0.0, 180.0),)))
        await rig.until(lambda: sup.stats.loci_rejected == 1)
        assert rig.plant.dacs == ZERO
        assert np.abs(np.subtract(rig.plant.q_deg, start)).max() < 1.0  # it only sagged
        assert not rig.received(NewDemand)
        assert set(rig.modes) == {"fault"}


# ---------------------------------------------------------------- the following-error guard


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(st.floats(-150, 150), st.floats(-30, 110), st.floats(90, 180)),
    st.tuples(*(st.floats(-3.0, 3.0),) * 3),
)
def test_the_displacement_bound_holds(q: tuple[float, float, float], d: tuple[float, ...]) -> None:
    """No point of the links moves further than the bound (elbow and fore-tip suffice: the
    capsules' axes are straight between them), and the pose-free figure is its worst case."""
    q_to = np.asarray(q)
    q_from = q_to - np.asarray(d)
    (e0, f0), (e1, f1) = elbow_and_foretip(q_from), elbow_and_foretip(q_to)
    moved = max(float(np.linalg.norm(e1 - e0)), float(np.linalg.norm(f1 - f0)))
    bound = displacement_bound_mm(q_to, np.asarray(d))
    assert moved <= bound + 1e-9
    assert bound <= 10.0 * float(np.linalg.norm(d)) / skin_deg(10.0) + 1e-9


def test_skin_in_degrees() -> None:
    assert skin_deg(10.0) == pytest.approx(math.degrees(10.0 / math.hypot(380, 380, 160)))
    assert 1.0 < skin_deg(10.0) < 1.05


def test_guard_trips_off_the_segment_only_when_it_lasts_and_on_time() -> None:
    guard = FollowingGuard(10.0, 0.15)
    a = np.rint(np.multiply((0.0, 0.0, 180.0), CPD)).astype(np.int64)
    b = np.rint(np.multiply((60.0, 0.0, 180.0), CPD)).astype(np.int64)
    guard.command(a, b)
    on = np.rint(np.multiply((30.0, 0.5, 179.5), CPD)).astype(np.int64)
    off = np.rint(np.multiply((30.0, 2.0, 180.0), CPD)).astype(np.int64)  # pushed 2° up
    assert guard.off_course(0.0, on, True) is None
    assert guard.off_course(0.01, off, True) is None  # not yet for long
    assert guard.off_course(0.12, off, False) is None  # a late cycle starts the count again
    assert guard.off_course(0.13, off, True) is None
    why = guard.off_course(0.29, off, True)
    assert why is not None and "off the segment" in why.reason


def test_a_jammed_joint_leaving_its_segment_trips_the_guard_before_the_collision_rule() -> None:
    """A coordinated diagonal move: the shoulder jams while base and elbow go on; the arm
    is held (with a COLLISION report) while still within the safety skin, long before the
    §7.4b rule's three low-speed readings would have stopped it."""
    arm = lockstep((0.0, 0.0, 180.0))
    sup = arm.supervisor
    goal = (60.0, 45.0, 120.0)
    assert sup.accept_locus(locus(1, (goal,)))
    arm.run(0.2)
    assert sup.mode is ArmMode.FOLLOWING
    q_jam = np.array(arm.plant.q_deg)
    arm.plant.jam(1)
    assert arm.run(1.0, until=lambda: sup.stats.following_errors == 1)
    assert sup.mode.value == "holding" and sup.stats.collisions == 0
    report = [m for m in arm.messages if isinstance(m, Collision)]
    assert len(report) == 1 and "following error" in report[0].reason
    assert report[0].joint == 1
    q = np.array(arm.plant.q_deg)
    moved = np.abs(q - q_jam)
    assert moved[1] < 0.2 and moved[0] < 5.0  # caught within a few degrees of the base
    arm.run(0.5)
    assert not arm.of(ViaPoint)  # and it stays held


def test_coordinated_moves_keep_to_their_segment() -> None:
    """Without coordination this move leaves its straight segment by 35°."""
    start, goal = np.array((0.0, 0.0, 180.0)), np.array((120.0, 60.0, 120.0))
    arm = lockstep((0.0, 0.0, 180.0))
    assert arm.supervisor.accept_locus(locus(1, ((120.0, 60.0, 120.0),)))
    assert arm.run(5.0, until=lambda: bool(arm.of(ViaPoint)))
    q = np.array(arm.q_trace)
    d = goal - start
    t = np.clip((q - start) @ d / (d @ d), 0.0, 1.0)
    off = np.linalg.norm(q - (start + t[:, np.newaxis] * d), axis=1)
    assert off.max() < 0.5
    assert arm.supervisor.stats.following_errors == 0


# ---------------------------------------------------------------- the locus check


def test_locus_check_refuses_the_bench_and_blocked_units(can_units: np.ndarray) -> None:
    check = LocusCheck()
    assert check.refusal(BESIDE_CAN, [THROUGH_CAN]) is None  # no world from vision yet
    assert "bench" in str(check.refusal(BESIDE_CAN, [(60.0, -20.0, 130.0)]))
    check.set_blocked(5.0, can_units)
    assert "BLOCKED" in str(check.refusal(BESIDE_CAN, [THROUGH_CAN]))
    assert check.refusal(ABOVE_CAN[0], [ABOVE_CAN[1]]) is None
    check.clear_world()
    assert check.refusal(BESIDE_CAN, [THROUGH_CAN]) is None
    with pytest.raises(ValueError, match="grid"):
        check.set_blocked(5.0, np.zeros((3, 3, 3), dtype=bool))


def test_a_locus_through_a_blocked_world_is_refused_whole_and_the_arm_holds(
    can_units: np.ndarray,
) -> None:
    arm = lockstep(BESIDE_CAN)
    sup = arm.supervisor
    sup.world.set_blocked(5.0, can_units)
    arm.run(0.1)
    arm.messages.clear()
    assert not sup.accept_locus(locus(1, ((90.0, 20.0, 150.0), THROUGH_CAN)))
    assert sup.stats.loci_refused_by_world == 1 and sup.mode is ArmMode.HOLDING
    arm.run(0.5)
    assert not arm.of(NewDemand) and sup.path_id == 0
    assert np.abs(np.subtract(arm.plant.q_deg, BESIDE_CAN)).max() < 0.2
    # a clear one is taken
    assert sup.accept_locus(locus(2, ABOVE_CAN))
    assert arm.run(6.0, until=lambda: len(arm.of(ViaPoint)) == 2)


async def test_a_forged_planner_locus_through_the_can_after_visions_transfer_is_refused(
    can_units: np.ndarray,
) -> None:
    """Over a real bus: vision's BLOCKED transfer to the planner, overheard by the
    controller; then a locus "from the planner" straight through the can."""
    async with open_rig(start_deg=BESIDE_CAN) as rig:
        sup = rig.app.supervisor
        await rig.vision.send_transfer("planner", CONTENT_BLOCKED, encode_blocked(5.0, can_units))
        await rig.until(lambda: sup.world.world_version == 1)
        await rig.send_locus(locus(9, (THROUGH_CAN,)))
        await rig.until(lambda: sup.stats.loci_refused_by_world == 1)
        await rig.sim_sleep(0.5)
        assert sup.mode is ArmMode.HOLDING
        assert not any(d.path_id == 9 for d in rig.received(NewDemand) if isinstance(d, NewDemand))
        assert clearance_mm(np.array(rig.q_trace), [CAN]).min() > 0.0
        await rig.send_locus(locus(10, ABOVE_CAN))
        await rig.until(
            lambda: any(isinstance(v, ViaPoint) and v.path_id == 10 for v in rig.received(ViaPoint))
        )
        # an empty transfer from vision is "all clear": the same locus is taken then
        await rig.vision.send_transfer("planner", CONTENT_BLOCKED, b"")
        await rig.until(lambda: sup.world.world_version == 2)
        assert sup.world.blocked is None


# ---------------------------------------------------------------- entering / leaving


def _replay(base_deg: np.ndarray, min_interval_s: float = 0.2) -> list[tuple[float, type]]:
    """Feed θ1 readings (shoulder 0°, elbow 180°) as encoder counts at 100 Hz to an
    `AreaWatch` with the default servo's numbers; returns (time, kind) of each event."""
    cfg = ControllerConfig()
    laws = cfg.servo.laws()
    messages: list[Message] = []
    watch = AreaWatch(
        CameraCalibration().work_area_contains,
        messages.append,
        np.array([law.decel_cpp2 for law in laws]),
        np.asarray(cfg.servo.full_speed_cpp()),
        cfg.servo.via_tol_counts,
        cfg.servo.period_s,
        min_interval_s,
    )
    events: list[tuple[float, type]] = []
    sent = 0
    counts = np.rint(np.multiply((base_deg[0], 0.0, 180.0), CPD)).astype(np.int64)
    watch.reset(counts)
    for k, b in enumerate(base_deg[1:], start=1):
        last = counts
        counts = np.rint(np.multiply((b, 0.0, 180.0), CPD)).astype(np.int64)
        rate = (counts - last).astype(np.float64)
        now_in, ahead_in = watch.predict(counts, rate)
        watch.update(k * 0.01, counts, ahead_in)
        for m in messages[sent:]:
            events.append((k * 0.01, type(m)))
        sent = len(messages)
    return events


def _never_two_within(events: list[tuple[float, type]], interval_s: float) -> bool:
    times = [t for t, _ in events]
    return all(b - a >= interval_s - 1e-9 for a, b in zip(times, times[1:], strict=False))


def test_entering_once_while_the_base_rises_steadily() -> None:
    """θ1 rising at 2°/s across the edge of the area (≈ 24° stretched out): one entering."""
    base = 15.0 + 2.0 * np.arange(0, 1000) * 0.01
    events = _replay(base)
    assert [kind for _, kind in events] == [RobotEntering]
    assert not CameraCalibration().work_area_contains(
        np.array([[base[int(events[0][0] * 100)], 0.0, 180.0]])
    )[0]  # before the arm got there


def test_a_jittery_base_at_the_edge_does_not_flap() -> None:
    """θ1 creeping up through the edge and back with ±0.4° of jitter (the measured speed, and
    with it the predicted stop, swinging back and forth every cycle): one entering, one
    leaving once the arm is clearly out, never two within 200 ms."""
    rng = np.random.default_rng(42)
    up = np.linspace(0.0, 40.0, 1500)
    base = np.concatenate([up, up[::-1], np.zeros(100)]) + rng.uniform(-0.4, 0.4, 3100)
    events = _replay(base)
    assert [kind for _, kind in events] == [RobotEntering, RobotLeaving]
    assert _never_two_within(events, 0.2)


def test_leaving_after_the_dwell_once_clearly_out() -> None:
    there = np.linspace(0.0, 60.0, 120)
    back = np.linspace(60.0, -40.0, 200)
    events = _replay(np.concatenate([there, back, np.full(100, -40.0)]))
    assert [kind for _, kind in events] == [RobotEntering, RobotLeaving]
    assert _never_two_within(events, 0.2)


# ---------------------------------------------------------------- the state machine


def test_the_transition_table_is_the_only_way() -> None:
    arm = lockstep()
    sup = arm.supervisor
    assert sup.mode is ArmMode.PARKED or sup.mode is ArmMode.HOLDING
    with pytest.raises(TransitionNotAllowed):
        sup._go(ArmMode.CALIBRATING, "no way back into calibration")
    sup.fault("test")
    assert TRANSITIONS[ArmMode.FAULT] == frozenset()
    with pytest.raises(TransitionNotAllowed):
        sup._go(ArmMode.FOLLOWING, "a fault is for good")
    assert set(TRANSITIONS) == set(ArmMode)


def test_stop_while_calibrating_is_a_fault() -> None:
    """The encoder zero is not known until calibration ends: a stop then cannot be undone."""
    messages: list[Message] = []
    area = CameraCalibration().work_area_contains
    sup = Supervisor(make_config(calibrate=True), area, messages.append, time.time)
    sup.start(np.zeros(3, dtype=np.int64), (False, False, False))
    assert sup.mode is ArmMode.CALIBRATING
    assert sup.cycle(np.zeros(3, dtype=np.int64), 0.01, (False, False, False)) != ZERO
    sup.stop("G64 link failing")
    assert sup.mode.value == "fault"
    assert not sup.accept_locus(locus(1, ((10.0, 0.0, 180.0),)))


def test_environment_changed_keeps_out_then_a_locus_lifts_it() -> None:
    arm = lockstep((-20.0, 0.0, 180.0))
    sup = arm.supervisor
    assert sup.accept_locus(locus(1, ((90.0, 0.0, 180.0),)))
    arm.run(0.1)
    sup.environment_changed()
    assert sup.mode is ArmMode.KEEPING_OUT
    assert arm.run(3.0, until=lambda: sup.mode is ArmMode.HOLDING)
    assert sup.stats.env_holds == 1
    assert sup.accept_locus(locus(2, ((90.0, 0.0, 180.0),)))
    assert sup.mode.value == "following"
