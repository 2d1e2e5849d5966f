"""The servo, strategic and supervisory levels against the sim's plant in lock-step (no bus)."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.messages import ArmMode, Collision, LutChange, MoveFlags, NewDemand, State, ViaPoint
from tests.controller.helpers import CPD, FIG_7_6, lockstep, locus, make_config

GOAL_TOL = 4
VIA_TOL_DEG = 1.0


def goal_counts(q_deg: tuple[float, float, float]) -> np.ndarray:
    return np.rint(np.multiply(q_deg, CPD))


STEPS = [
    # (start, goal): each joint stepped on its own, large and small, in both directions,
    # where gravity, the spring and the base's load friction differ.
    ((0.0, 0.0, 180.0), (90.0, 0.0, 180.0)),
    ((0.0, 90.0, 180.0), (-60.0, 90.0, 180.0)),
    ((0.0, 0.0, 180.0), (0.5, 0.0, 180.0)),
    ((0.0, 0.0, 180.0), (0.0, 60.0, 180.0)),
    ((0.0, 60.0, 180.0), (0.0, -20.0, 180.0)),
    ((0.0, 45.0, 120.0), (0.0, 40.0, 120.0)),
    ((0.0, 0.0, 180.0), (0.0, 0.0, 100.0)),
    ((0.0, 45.0, 100.0), (0.0, 45.0, 170.0)),
]


@pytest.mark.parametrize(("start", "goal"), STEPS)
def test_step_settles_within_goal_tolerance_without_overshoot(start: tuple, goal: tuple) -> None:
    arm = lockstep(start)
    arm.supervisor.accept_locus(locus(1, (goal,)))
    assert arm.run(4.0, until=lambda: bool(arm.of(ViaPoint)))
    arm.run(1.0)  # and it stays there
    joint = int(np.flatnonzero(np.subtract(goal, start))[0])
    q = np.array(arm.counts_trace)[:, joint]  # what the encoder reads: §6.5's "encoder readings"
    target = goal[joint] * CPD[joint]
    sign = np.sign(goal[joint] - start[joint])
    overshoot_counts = np.max(sign * (q - target))
    assert overshoot_counts <= GOAL_TOL, f"overshoot {overshoot_counts:.1f} counts"
    final = arm.supervisor.counts[joint] - round(target)
    assert abs(final) <= GOAL_TOL
    via = arm.of(ViaPoint)[0]
    assert abs(via.q_deg[joint] - goal[joint]) * CPD[joint] <= GOAL_TOL + 0.5


def test_via_point_path_followed_within_one_degree() -> None:
    arm = lockstep((0.0, 0.0, 180.0))
    arm.supervisor.accept_locus(locus(5, FIG_7_6))
    assert arm.run(15.0, until=lambda: len(arm.of(ViaPoint)) == 3)
    vias = arm.of(ViaPoint)
    assert [v.move for v in vias] == [0, 1, 2]
    for v, q in zip(vias, FIG_7_6, strict=True):
        assert np.max(np.abs(np.subtract(v.q_deg, q))) <= VIA_TOL_DEG
    assert (
        np.max(np.abs(np.rint(np.multiply(vias[-1].q_deg, CPD)) - goal_counts(FIG_7_6[-1])))
        <= GOAL_TOL
    )
    demands = arm.of(NewDemand)
    assert [d.move for d in demands if d.path_id == 5] == [0, 1, 2]
    # Each next destination is generated as the previous via point is passed, never before.
    for d, v in zip(demands[1:], vias[:-1], strict=False):
        assert d.t >= v.t


def test_state_sent_at_once_with_new_path_id() -> None:
    arm = lockstep()
    arm.run(0.2)
    arm.messages.clear()
    arm.supervisor.accept_locus(locus(42, ((10.0, 0.0, 180.0),)))
    states = arm.of(State)
    assert states and states[0].path_id == 42 and states[0].mode == "following"


def test_jammed_joint_triggers_collision_stop_within_three_readings() -> None:
    arm = lockstep((0.0, 0.0, 180.0))
    arm.supervisor.accept_locus(locus(3, ((90.0, 0.0, 180.0),)))
    arm.run(0.4)
    arm.plant.jam(0)
    t_jam = arm.plant.t_s
    safety = make_config().safety
    assert arm.run(1.0, until=lambda: bool(arm.of(Collision)))
    hit = arm.of(Collision)[0]
    assert hit.joint == 0 and hit.detector == "controller"
    # The rule: three consecutive low-velocity readings; the first may straddle the jam.
    assert hit.t - t_jam <= (safety.readings + 1) * safety.reading_period_s + 1e-6
    assert arm.supervisor.mode is ArmMode.STOPPED
    arm.run(0.1)
    assert arm.dacs_trace[-1] == (0x80, 0x80, 0x80)


def test_no_false_collision_on_the_fig_7_6_path_and_idle_task() -> None:
    arm = lockstep(cfg=make_config(idle=True))
    arm.supervisor.accept_locus(locus(1, FIG_7_6))
    arm.run(9.0)
    assert not arm.of(Collision)
    assert arm.supervisor.mode is ArmMode.IDLE


def test_stop_zeroes_the_drive_until_a_new_locus() -> None:
    arm = lockstep()
    arm.supervisor.accept_locus(locus(1, ((60.0, 0.0, 180.0),)))
    arm.run(0.3)
    arm.supervisor.stop("peak detector")
    arm.run(0.2)
    assert set(arm.dacs_trace[-20:]) == {(0x80, 0x80, 0x80)}
    arm.supervisor.accept_locus(locus(2, ((0.0, 0.0, 180.0),)))
    assert arm.run(4.0, until=lambda: any(v.path_id == 2 for v in arm.of(ViaPoint)))


FIG_7_6_CHANGES = [
    # (move, joint, flags): what the adapter of §7.3 finds on this path.  The base turns
    # back at 100° (irregular stop) and runs on through 50° (irrelevant stop); the
    # shoulder runs on through 45°; the elbow runs on through 140° and turns back at 100°.
    (0, 0, MoveFlags.CHANGE_LUT),
    (0, 2, MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT),
    (1, 0, MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT),
    (1, 1, MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT),
    (1, 2, MoveFlags.CHANGE_LUT),
]


def test_lut_change_adaption_shortens_the_fig_7_6_path() -> None:
    """§7.5: the same path with the optimum tables, then after the §7.3 LUT changes."""

    def run_path(adapt: bool) -> float:
        arm = lockstep()
        flags = [MoveFlags.NONE, MoveFlags.NONE, MoveFlags.VITAL] if adapt else None
        arm.supervisor.accept_locus(locus(1, FIG_7_6, flags=flags))
        if adapt:
            for move, joint, f in FIG_7_6_CHANGES:
                assert arm.supervisor.lut_change(LutChange(move, f, joint))
        t0 = arm.plant.t_s
        assert arm.run(15.0, until=lambda: len(arm.of(ViaPoint)) == 3)
        assert np.max(np.abs(arm.supervisor.counts - goal_counts(FIG_7_6[-1]))) <= GOAL_TOL
        return arm.plant.t_s - t0

    optimum = run_path(adapt=False)
    adapted = run_path(adapt=True)
    assert adapted < 0.9 * optimum, (optimum, adapted)


def test_locus_outside_limits_is_refused_and_changes_nothing() -> None:
    arm = lockstep()
    arm.supervisor.accept_locus(locus(1, ((30.0, 0.0, 180.0),)))
    arm.run(0.2)
    before = (arm.supervisor.path_id, arm.supervisor.mode)
    assert not arm.supervisor.accept_locus(locus(2, ((30.0, 0.0, 200.0),)))
    assert (arm.supervisor.path_id, arm.supervisor.mode) == before
    assert arm.supervisor.stats.loci_rejected == 1


def test_pass_through_points_are_passed_without_stopping() -> None:
    """The planner's intermediate configurations (non-vital, IRRELEVANT, 5° apart): run through."""
    start, goal = np.array([0.0, 0.0, 180.0]), np.array([60.0, 40.0, 120.0])
    q = tuple(
        tuple(float(v) for v in start + f * (goal - start)) for f in np.linspace(0, 1, 13)[1:]
    )
    times = {}
    for name, flags in (("vital", None), ("pass", [MoveFlags.IRRELEVANT] * 11 + [MoveFlags.VITAL])):
        arm = lockstep(tuple(start))
        arm.supervisor.accept_locus(locus(1, q, flags=flags))  # type: ignore[arg-type]
        done = arm.run(15.0, until=lambda a=arm: len(a.of(ViaPoint)) == 12)  # type: ignore[misc]
        assert done
        times[name] = arm.plant.t_s
        # Every joint came within the via tolerance of every via point (at its own moment).
        counts = np.array(arm.counts_trace)
        for p in q:
            assert np.all(np.min(np.abs(counts - goal_counts(p)), axis=0) <= 80)
        assert np.max(np.abs(arm.supervisor.counts - goal_counts(q[-1]))) <= GOAL_TOL
        assert not arm.of(Collision)
        if name == "pass":  # the base never slowed to a stop between the points
            speed = np.abs(np.diff(np.array(arm.q_trace)[:, 0])) / arm.period_s
            moving = np.array(arm.t_trace[1:]) < arm.of(ViaPoint)[-2].t - 0.05
            assert np.min(speed[moving][20:]) > 5.0
    assert times["pass"] < 0.9 * times["vital"], times
