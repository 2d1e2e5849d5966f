"""Unit tests of the levels: law and tables, strategic choice, clock, collision rule, config."""

from __future__ import annotations

import statistics
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.messages import MoveFlags
from services.controller.config import ControllerConfig, SafetyConfig, load_config, parse_config
from services.controller.luts import (
    LawParams,
    StrategicLevel,
    TableKind,
    TableStack,
    build_table,
    law,
    variant,
)
from services.controller.safety import CollisionDetector
from services.controller.servo import CycleClock, drive_to_dacs

PARAMS = LawParams(
    decel_cpp2=2.4, prop_band_counts=40.0, kp=0.01, kd=0.05, full_speed_cpp=60.0, min_drive=0.03
)


def drive(e: float, de: float, params: LawParams = PARAMS) -> float:
    return float(law(params, np.array([e]), np.array([de]))[0])


def test_fig_3_17_regions() -> None:
    # Far from the target, at rest or slow: full drive towards it.
    assert drive(5000.0, 0.0) == 1.0
    assert drive(-5000.0, 0.0) == -1.0
    # Approaching fast, well inside the switching region (above the switching curve
    # v = √(2a(|e| − K)): at 300 counts it is 35 counts/period): full reverse.
    speed = 60.0
    assert drive(300.0, -speed) == -1.0
    assert drive(-300.0, speed) == 1.0
    # Just on the curve: the curve's own drive, so the joint follows it down.
    on_curve = float(np.sqrt(2 * 2.4 * (300.0 - 40.0)))
    assert drive(300.0, -on_curve) == pytest.approx(on_curve / 60.0)
    # Same speed, still before the switching curve: full drive.
    assert drive(2000.0, -speed) == 1.0
    # Near the target: proportional, no more than kp·e + kd·δe (plus the friction floor).
    assert drive(20.0, 0.0) == pytest.approx(0.2)
    assert drive(20.0, -2.0) == pytest.approx(0.1)
    assert drive(3.0, 0.0) == pytest.approx(0.03)  # friction floor outside the dead band
    assert drive(1.0, 0.0) == pytest.approx(0.01)  # inside the dead band: proportional only


@given(st.floats(-30000, 30000), st.floats(-500, 500))
def test_optimum_law_is_odd_and_bounded(e: float, de: float) -> None:
    a, b = drive(e, de), drive(-e, -de)
    assert -1.0 <= a <= 1.0
    if e != 0.0:
        assert a == pytest.approx(-b, abs=1e-12)


def test_table_lookup_reproduces_the_law() -> None:
    table = build_table(TableKind.OPTIMUM, PARAMS)
    stack = TableStack((table, table, table))
    rng = np.random.default_rng(42)
    for _ in range(50):
        e = rng.uniform(-3000, 3000, 3)
        de = rng.uniform(-80, 80, 3)
        exact = law(PARAMS, e, de)
        looked = stack.lookup(e, de)
        # Close to the law away from its one discontinuity, |e| = K.
        smooth = np.abs(np.abs(e) - PARAMS.prop_band_counts) > 5
        np.testing.assert_allclose(looked[smooth], exact[smooth], atol=0.03)
    # On grid points the table is exact.
    i, j = 200, 190
    np.testing.assert_allclose(
        stack.lookup(np.full(3, table.e_axis[i]), np.full(3, table.de_axis[j])), table.values[i, j]
    )


def test_irrelevant_table_keeps_a_creep_and_irregular_table_a_low_gain() -> None:
    irr = variant(PARAMS, TableKind.IRRELEVANT, creep=0.2)
    low = variant(PARAMS, TableKind.IRREGULAR, gain=0.3)
    assert drive(0.0, 0.0, irr) == pytest.approx(0.2)  # preset output at zero error
    assert drive(0.0, -5.0, irr) == pytest.approx(0.2)  # never stops in its direction
    assert drive(-40.0, 0.0, irr) == pytest.approx(0.1)  # past the point: the creep ramps out
    assert drive(-80.0, 0.0, irr) == pytest.approx(0.0)
    assert -0.2 <= drive(-200.0, 0.0, irr) < 0  # overshot far: pulls back, gently
    assert drive(5000.0, 0.0, low) == pytest.approx(0.3)
    assert abs(drive(-5000.0, 0.0, low)) == pytest.approx(0.3)
    with pytest.raises(ValueError):
        variant(PARAMS, TableKind.IRREGULAR, gain=0.0)
    with pytest.raises(ValueError):
        variant(PARAMS, TableKind.IRRELEVANT, creep=1.0)


def test_strategic_level_resolves_flags_and_lut_changes() -> None:
    level = StrategicLevel((PARAMS, PARAMS, PARAMS), (50.0, 50.0, 50.0), 0.25, 0.35, 0.5)
    change = int(MoveFlags.CHANGE_LUT)
    assert level.select(0, int(MoveFlags.VITAL), final=False).kinds == (TableKind.OPTIMUM,) * 3
    # A flag byte that changes the table without being vital: for all joints.
    sel = level.select(1, change | int(MoveFlags.IRRELEVANT), final=False)
    assert sel.kinds == (TableKind.IRRELEVANT,) * 3 and not sel.latch_at_start.any()
    sel = level.select(1, change, final=False)
    assert sel.kinds == (TableKind.IRREGULAR,) * 3 and sel.latch_at_start.all()
    # Vital moves are never changed; the goal is always vital.
    assert (
        level.select(1, change | int(MoveFlags.VITAL), final=False).kinds
        == (TableKind.OPTIMUM,) * 3
    )
    assert level.select(2, change, final=True).kinds == (TableKind.OPTIMUM,) * 3
    # Per-joint LUT-CHANGE overrides the locus flags; without the change bit it reverts.
    level.note_change(1, 2, change | int(MoveFlags.IRRELEVANT), 1.0, 0.1)
    assert level.select(1, int(MoveFlags.VITAL), final=False).kinds == (
        TableKind.OPTIMUM,
        TableKind.OPTIMUM,
        TableKind.IRRELEVANT,
    )
    level.note_change(1, 2, int(MoveFlags.NONE), 1.0, 0.0)
    assert level.changes == {}
    # A pass-through point (IRRELEVANT without CHANGE_LUT): only the joints that go on.
    on = np.array([True, False, True])
    sel = level.select(3, int(MoveFlags.IRRELEVANT), final=False, continues=on)
    assert sel.kinds == (TableKind.IRRELEVANT, TableKind.OPTIMUM, TableKind.IRRELEVANT)
    assert sel.stack.tables[0].params.creep == 0.5 and not sel.latch_at_start.any()
    vital = level.select(3, int(MoveFlags.IRRELEVANT | MoveFlags.VITAL), final=False, continues=on)
    assert vital.kinds == (TableKind.OPTIMUM,) * 3
    with pytest.raises(ValueError):
        level.note_change(0, 3, change, 1.0, 0.0)
    with pytest.raises(ValueError):
        level.note_change(0, 0, change, 1.5, 0.0)


def test_drive_to_dacs_is_offset_binary() -> None:
    assert drive_to_dacs(np.zeros(3), np.ones(3)) == (0x80, 0x80, 0x80)
    assert drive_to_dacs(np.array([1.0, -1.0, 0.5]), np.array([1.0, 1.0, -1.0])) == (
        0xFF,
        0x01,
        0x40,
    )
    assert drive_to_dacs(np.array([5.0, -5.0, 0.0]), np.ones(3)) == (0xFF, 0x01, 0x80)


class FakeTime:
    """A timer whose sleeps overshoot by `late_s`, like epoll's millisecond rounding."""

    def __init__(self, late_s: float) -> None:
        self.t = 100.0
        self.late_s = late_s

    def timer(self) -> float:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.t += seconds + self.late_s


async def test_clock_keeps_its_deadlines_without_drift() -> None:
    """Sleeps overshoot by 0.9 ms, every cycle works 2 ms of its 5: deadlines stay k·period."""
    fake = FakeTime(late_s=0.0009)
    clock = CycleClock(0.005, timer=fake.timer, sleep=fake.sleep)
    await clock.tick()
    start = fake.t
    for k in range(1, 201):
        await clock.tick()
        assert clock.deadline() == pytest.approx(start + k * 0.005)
        assert fake.t - clock.deadline() == pytest.approx(0.0009)  # never more than one overshoot
        fake.t += 0.002  # the cycle's work
    assert clock.overruns == 0
    assert statistics.median(clock.intervals_s) == pytest.approx(0.005)
    # A naive sleep(period) loop would have drifted by 200 × 2.9 ms by now.
    assert fake.t - start == pytest.approx(200 * 0.005 + 0.0009 + 0.002)


async def test_clock_skips_missed_deadlines_and_counts_them() -> None:
    fake = FakeTime(late_s=0.0)
    clock = CycleClock(0.002, timer=fake.timer, sleep=fake.sleep)
    await clock.tick()
    start = fake.t
    fake.t += 0.0111  # a stall of five and a half periods
    await clock.tick()
    assert (
        clock.overruns == 4
    )  # cycles due at 2, 4, 6 and 8 ms skipped; the one due at 10 ms runs late
    assert clock.deadline() == pytest.approx(start + 5 * 0.002)
    await clock.tick()
    assert fake.t == pytest.approx(start + 6 * 0.002)  # back on the grid, not bunched up


async def test_real_clock_median_interval_is_the_period() -> None:
    clock = CycleClock(0.005)
    for _ in range(30):
        await clock.tick()
    assert statistics.median(clock.intervals_s) == pytest.approx(0.005, abs=0.002)


async def test_unthrottled_clock_is_cycles_times_period() -> None:
    clock = CycleClock(0.01, throttled=False)
    t0 = clock.now()
    for _ in range(250):
        assert await clock.tick() == 0.01
    assert clock.now() - t0 == pytest.approx(2.5)


def test_collision_rule_needs_three_consecutive_readings() -> None:
    cfg = SafetyConfig(
        reading_period_s=0.05, low_speed_deg_s=2.0, large_error_counts=400, readings=3
    )
    det = CollisionDetector(cfg, (80, 83, 80))
    big = np.array([1000, 0, 0])
    counts = np.zeros(3, dtype=np.int64)
    assert det.update(0.0, counts, big) is None
    assert det.update(0.05, counts, big) is None  # 1
    assert det.update(0.10, counts, big) is None  # 2
    assert det.update(0.10 + 0.02, counts, big) is None  # between readings: not a reading
    assert det.update(0.15, counts, big) == 0  # 3
    det.reset()
    # Moving (faster than 2 °/s), or a small error: never.
    t = 0.0
    for _ in range(10):
        t += 0.05
        counts = counts + np.array([80, 0, 0])  # 16 °/s
        assert det.update(t, counts, big) is None
    for _ in range(10):
        t += 0.05
        assert det.update(t, counts, np.array([100, 0, 0])) is None
    # A reading after a long gap is discarded and breaks nothing.
    det.reset()
    assert det.update(0.0, counts, big) is None
    assert det.update(0.05, counts, big) is None
    assert det.update(0.10, counts, big) is None
    assert det.update(1.0, counts, big) is None  # 0.9 s gap: discarded
    assert det.update(1.05, counts, big) == 0


def test_config_from_toml_and_clear_errors(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        "[servo]\nrate_hz = 200\n"
        "[[servo.joints]]\nkp = 0.02\n[[servo.joints]]\n[[servo.joints]]\ndac_sign = -1\n"
        "[idle]\nwaist_deg = [-20, 20]\n"
    )
    cfg = load_config(path)
    assert cfg.servo.rate_hz == 200 and cfg.servo.period_s == 0.005
    assert cfg.servo.joints[0].kp == 0.02 and cfg.servo.joints[2].dac_sign == -1
    assert cfg.idle.waist_deg == (-20.0, 20.0)
    assert load_config(None) == ControllerConfig()
    bad = [
        ({"servo": {"rate": 1}}, r"\[controller.servo\] unknown key\(s\) 'rate'"),
        ({"servo": {"rate_hz": "fast"}}, "servo.rate_hz must be a number"),
        ({"servo": {"rate_hz": -5}}, "rate_hz"),
        ({"servo": {"joints": [{}]}}, "list of 3"),
        ({"idle": {"waist_deg": [-200, 30]}}, "outside the joint limits"),
        ({"calibration": {"order": [0, 0, 1]}}, "permutation"),
        ({"safety": {"reading_period_s": 0.001}}, "at least one servo period"),
    ]
    for data, text in bad:
        with pytest.raises(ValueError, match=text):
            parse_config(data)
