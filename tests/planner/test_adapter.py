"""Path Adapter: §8.6 rules with the §8.7 tests and fig 8.29, time model, §7.3 LUT adaption."""

from __future__ import annotations

import numpy as np
import pytest

from cell.grid import JointGrid
from protocol.messages import MoveFlags
from services.planner.adapter import CurrentAdapter, apply_rules, joints_moving, rule_via
from services.planner.timing import TimingConfig, motion_time_s, speed_limits

GRID = JointGrid(5.0)
TIMING = TimingConfig()


def test_rules_reproduce_figure_8_29() -> None:
    rule, via = rule_via((70, 0, 100), (150, -30, 100))  # type: ignore[misc]
    assert rule == "i" and via.tolist() == [110, 10, 120]
    rule, via = rule_via((90, 20, 150), (30, 75, 125))  # type: ignore[misc]
    assert rule == "i" and via.tolist() == [60, 45, 140]
    assert rule_via((10, 20, 150), (10, 20, 150)) is None


def test_time_model_speed_limits_follow_section_8_6() -> None:
    v = speed_limits(np.array([[0, 0, 180], [0, 90, 180], [0, 0, 90]], float), TIMING)
    assert v[0, 0] > v[1, 0]  # base: balanced arm is faster (rule i)
    assert v[2, 1] > v[0, 1]  # shoulder: folded forearm is faster (rule ii)
    assert np.all(v[:, 2] == TIMING.speed_deg_s[2])


def test_trapezoid_and_triangle_profiles() -> None:
    cfg = TimingConfig(
        speed_deg_s=(50, 50, 50), accel_deg_s2=(100, 100, 100), base_friction=0, shoulder_gravity=0
    )
    assert motion_time_s([[0, 0, 180], [100, 0, 180]], cfg) == pytest.approx(100 / 50 + 50 / 100)
    assert motion_time_s([[0, 0, 180], [4, 0, 180]], cfg) == pytest.approx(2 * np.sqrt(4 / 100))
    stops = motion_time_s([[0, 0, 180], [50, 0, 180], [100, 0, 180]], cfg)
    through = motion_time_s([[0, 0, 180], [50, 0, 180], [100, 0, 180]], cfg, stops=[])
    assert through < stops
    assert motion_time_s([[0, 0, 180], [100, 0, 180]], cfg, speed_scale=[0.5]) > 100 / 25


def test_section_8_7_rule_tests(capsys: pytest.CaptureFixture[str]) -> None:
    """The §8.7 test paths under our time model, next to the dissertation's measured times."""
    free = GRID.empty()
    # (i) base friction: START → GOAL via [0, 90, 180], then via the rule's point.
    start, goal = (140.0, 0.0, 180.0), (-140.0, 0.0, 180.0)
    made = rule_via(start, goal)
    assert made is not None and made[0] == "i"
    assert made[1].tolist() == [0, 0, 180]  # exactly the dissertation's modified via point
    orig_i = np.array([start, [0, 90, 180], goal])
    mod_i = np.array([start, made[1], goal])
    t_orig_i = motion_time_s(orig_i, TIMING, stops=[])
    t_mod_i = motion_time_s(mod_i, TIMING, stops=[])
    adapted_i = apply_rules(orig_i, free, GRID, TIMING)  # keeping the via, adding rule points
    # (ii) gravity: shoulder −10° → 90° with the elbow at 180°.
    orig_ii = np.array([[0, -10, 180], [0, 90, 180]], float)
    t_orig_ii = motion_time_s(orig_ii, TIMING)
    text_ii = np.array(
        [[0, -10, 180], [0, 50, 90], [0, 90, 180]], float
    )  # "in towards 90° until 50°"
    t_text_ii = motion_time_s(text_ii, TIMING, stops=[])
    adapted_ii = apply_rules(orig_ii, free, GRID, TIMING)
    rule_ii = np.round(adapted_ii.path_deg[1], 1).tolist() if adapted_ii.applied else "rejected"
    with capsys.disabled():
        print("\n§8.7 rule tests: ours (time model) vs dissertation (three RM-501s, measured)")
        print(
            f"  (i)  via [0,90,180] {t_orig_i:.2f} s → rule via [0,0,180] {t_mod_i:.2f} s, "
            f"saving {100 * (1 - t_mod_i / t_orig_i):.1f} %   | 4.44 → 4.14 s, 6.8 %"
        )
        print(
            f"       rules added to the original path: {[r for _, r in adapted_i.applied]}, "
            f"{adapted_i.time_before_s:.2f} → {adapted_i.time_after_s:.2f} s"
        )
        print(
            f"  (ii) elbow at 180°  {t_orig_ii:.2f} s → text path via [0,50,90] {t_text_ii:.2f} s; "
            f"rule via {rule_ii} "
            f"{adapted_ii.time_after_s:.2f} s   | 1.94 → 1.74 s, 10 %"
        )
    assert t_mod_i < t_orig_i
    assert adapted_i.time_after_s <= adapted_i.time_before_s
    # An adaption is kept only when it is faster under the model; never slower.
    assert adapted_ii.time_after_s <= t_orig_ii
    assert bool(adapted_ii.applied) == (adapted_ii.time_after_s < t_orig_ii)


def test_rules_are_applied_only_where_the_grid_stays_clear() -> None:
    path = np.array([[140, 60, 150], [-140, 60, 150]], float)
    free = apply_rules(path, GRID.empty(), GRID, TIMING)
    assert free.applied and free.saving_s > 0
    blocked = GRID.empty()
    via = GRID.nearest(free.path_deg[1])[0]
    blocked[tuple(via)] = True  # an obstacle right at the proposed via point
    kept = apply_rules(path, blocked, GRID, TIMING)
    assert not kept.applied and np.array_equal(kept.path_deg, path)


def test_current_adaption_over_repetitions() -> None:
    """§7.3 at a non-vital via point: the start markers of the move into it and the move out
    of it equal (the joint restarts the way it went) → an irrelevant stop (creep grows each
    repetition); opposite (it turns back) → an irregular stop (gain falls); vital moves are
    never changed.  The dissertation reads the stop's transient and the restart's instead —
    opposite for an irrelevant stop (fig 7.1), equal for an irregular one (fig 7.2) — the
    same two cases; the adapter has the transients that follow each NEW-DEMAND, the starts."""
    adapter = CurrentAdapter(vital=(False, False, True))
    changes_by_rep = []
    for _ in range(3):
        adapter.marker(0, 2, +1)  # move 0: elbow drives +
        adapter.marker(
            1, 2, +1
        )  # move 1 restarts the elbow the same way → irrelevant stop at via 0
        adapter.marker(1, 0, +1)
        adapter.marker(2, 0, -1)  # the base reverses at via 1 → irregular stop
        changes_by_rep.append(adapter.end_repetition())
    first = {(c.move, c.joint): c for c in changes_by_rep[0]}
    assert (
        first[(0, 2)].flags == MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT
        and first[(0, 2)].creep > 0
    )
    assert first[(1, 0)].flags == MoveFlags.CHANGE_LUT and first[(1, 0)].gain < 1
    last = {(c.move, c.joint): c for c in changes_by_rep[-1]}
    assert last[(0, 2)].creep > first[(0, 2)].creep
    assert last[(1, 0)].gain < first[(1, 0)].gain
    assert adapter.flags(0) == MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT
    assert adapter.flags(2) == MoveFlags.VITAL
    vital = CurrentAdapter(vital=(True, True))
    vital.marker(0, 1, 1)
    vital.marker(1, 1, 1)
    assert vital.end_repetition() == []


def test_a_joint_that_stands_still_in_a_move_gets_no_change() -> None:
    """The shoulder does not move from the via point on: its transients there are the other
    joints' load on it, not a stop of its own, so its table is not changed (issue #15)."""
    path = np.array([(0.0, 0.0, 180.0), (40.0, 20.0, 160.0), (90.0, 20.0, 120.0)])
    moving = joints_moving(path, (0, 1, 2))
    assert moving == ((True, True, True), (True, False, True))
    adapter = CurrentAdapter(vital=(False, True), moving=moving)
    for joint in range(3):
        adapter.marker(0, joint, +1)
        adapter.marker(1, joint, +1)
    changed = {c.joint for c in adapter.end_repetition()}
    assert changed == {0, 2}
    assert adapter.restored().end_repetition() == []  # forgotten: nothing learned
