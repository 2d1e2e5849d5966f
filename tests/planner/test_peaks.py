"""Peak Detector on synthetic motor-current traces (§7.3–7.4)."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner.peaks import PeakConfig, PeakDetector, PeakEvent

RATE_HZ = 200.0
CFG = PeakConfig(
    gradient_a=0.25, level_a=1.5, level_s=5 / RATE_HZ, demand_window_s=0.25, demand_level_factor=2.0
)


def trace(duration_s: float, rng: np.random.Generator, noise_a: float = 0.02) -> np.ndarray:
    """Three joints at a steady running current with sensor noise."""
    n = int(duration_s * RATE_HZ)
    return 0.3 + noise_a * rng.standard_normal((n, 3))


def ramp(x: np.ndarray, joint: int, t_s: float, delta_a: float, length_s: float = 0.04) -> None:
    """A current transient: the level changes by delta_a over length_s, then stays."""
    i0 = int(t_s * RATE_HZ)
    n = int(length_s * RATE_HZ)
    x[i0 : i0 + n, joint] += np.linspace(0, delta_a, n)
    x[i0 + n :, joint] += delta_a


def run(
    x: np.ndarray,
    demands: list[tuple[int, float]],
    batch: int = 37,
    drive: np.ndarray | None = None,
) -> list[PeakEvent]:
    """Feed in odd-sized batches (transients straddle batch edges), with the NEW-DEMAND markers
    and, if given, the drive (DAC codes) at each sample."""
    det = PeakDetector(CFG)
    events: list[PeakEvent] = []
    pending = sorted(demands, key=lambda d: d[1])
    for start in range(0, len(x), batch):
        t0 = start / RATE_HZ
        while pending and pending[0][1] <= t0 + batch / RATE_HZ:
            det.new_demand(*pending.pop(0))
        dacs = () if drive is None else drive[start : start + batch]
        events += det.feed(t0, RATE_HZ, x[start : start + batch], dacs)
    return events


def test_noise_alone_gives_nothing() -> None:
    rng = np.random.default_rng(42)
    assert run(trace(5.0, rng), []) == []


def test_direction_change_is_an_expected_transient_not_a_collision() -> None:
    """A joint reversing after a NEW-DEMAND: a large current swing, negative then held."""
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    ramp(x, 2, 1.0, -1.2)
    ramp(x, 2, 1.06, 0.9)
    events = run(x, [(3, 0.98)])
    assert [e.kind for e in events] == ["transient", "transient"]
    assert [e.marker for e in events] == [-1, 1]
    assert all(e.joint == 2 and e.move == 3 for e in events)


def test_irrelevant_stop_gives_opposite_markers_irregular_gives_equal() -> None:
    """§7.3: stop then restart the same way → transients in opposite directions."""
    rng = np.random.default_rng(42)
    x = trace(3.0, rng)
    ramp(x, 0, 1.0, -0.6)  # decelerating into the non-vital via point
    ramp(x, 0, 1.5, 0.6)  # restarting in the same direction
    events = run(x, [(1, 0.99), (2, 1.49)])
    assert [(e.kind, e.marker, e.move) for e in events] == [
        ("transient", -1, 1),
        ("transient", 1, 2),
    ]


def test_hard_collision_by_level_with_the_counter() -> None:
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    x[300:340, 1] = 2.5  # a jammed joint: current held far above the level, no demand
    events = run(x, [(1, 0.2)])
    level = [e for e in events if e.reason == "level"]
    assert len(level) == 1 and level[0].joint == 1
    assert level[0].t == pytest.approx((300 + 5 - 1) / RATE_HZ)


def test_a_short_spike_above_the_level_is_not_a_collision() -> None:
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    x[300:303, 1] = 2.5  # three readings: the counter is reset before it reaches five
    assert not [e for e in run(x, []) if e.reason == "level"]


def test_transient_with_a_steady_drive_and_no_new_demand_is_a_collision() -> None:
    """§7.4 c: a transient neither a demand nor the drive explains is a change of load."""
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    ramp(x, 0, 1.2, 0.8)
    steady = np.full((len(x), 3), 200)
    events = run(x, [(1, 0.2)], drive=steady)
    assert [(e.kind, e.reason) for e in events] == [("collision", "unexpected transient")]


def test_a_transient_the_drive_explains_is_the_servos_own() -> None:
    """The servo braking onto its switching curve within a move: the DAC changed just before."""
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    ramp(x, 0, 1.2, 0.8)
    drive = np.full((len(x), 3), 200)
    drive[int(1.19 * RATE_HZ) :, 0] = 60  # the drive stepped 10 ms before the transient
    events = run(x, [(1, 0.2)], drive=drive)
    assert [e.kind for e in events] == ["driven"]
    # a drive change long before it explains nothing
    drive = np.full((len(x), 3), 200)
    drive[int(0.9 * RATE_HZ) :, 0] = 60
    assert [e.reason for e in run(x, [(1, 0.2)], drive=drive)] == ["unexpected transient"]


def test_without_the_drive_a_transient_is_not_judged() -> None:
    """A sender without the DACs: the transient is counted, never taken for a collision."""
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    ramp(x, 0, 1.2, 0.8)
    assert [e.kind for e in run(x, [(1, 0.2)])] == ["unjudged"]


def test_starting_current_inside_the_demand_window_is_allowed_a_higher_level() -> None:
    rng = np.random.default_rng(42)
    x = trace(2.0, rng)
    x[200:220, 0] = 2.2  # 100 ms of starting current after the demand: below 2 × level
    events = run(x, [(1, 0.99)])
    assert not [e for e in events if e.reason == "level"]


def test_bad_samples_are_refused() -> None:
    det = PeakDetector(CFG)
    with pytest.raises(ValueError, match="rows of drive"):
        det.feed(0.0, RATE_HZ, [[0.0, 0.0, 0.0]] * 3, [[128, 128, 128]] * 2)
    with pytest.raises(ValueError, match="finite"):
        det.feed(0.0, RATE_HZ, [[0.0, np.nan, 0.0]])
    with pytest.raises(ValueError, match="rate_hz"):
        det.feed(0.0, 0.0, [[0.0, 0.0, 0.0]])


def test_no_transient_across_a_gap_in_the_samples() -> None:
    """Batches lost (a router outage) or a restarted sim: the samples before the gap and those
    after it would make a jump that never happened — a false §7.4c stop in the fault campaign."""
    det = PeakDetector(CFG)
    before = np.full((40, 3), 0.3)
    before[-3:, 0] = (0.30, 0.32, 0.34)  # creeping up as the batch ends
    drive = np.full((40, 3), 200)
    assert det.feed(0.0, RATE_HZ, before, drive) == []
    later = np.full((40, 3), 0.3) + np.array([1.0, 0.0, 0.0])  # 2 s later, at another level
    assert det.feed(2.2, RATE_HZ, later, drive) == []
    assert det.counts["gaps"] == 1
    # contiguous batches are still stitched: a ramp split between two is found once
    x = np.full((80, 3), 0.3)
    ramp(x, 0, 0.19, 0.8, length_s=0.03)
    det = PeakDetector(CFG)
    events = det.feed(0.0, RATE_HZ, x[:39], drive[:39]) + det.feed(
        39 / RATE_HZ, RATE_HZ, x[39:], np.full((41, 3), 200)
    )
    assert [e.reason for e in events] == ["unexpected transient"]
