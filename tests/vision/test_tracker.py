"""Movement detection with limits and debouncing (§5.5)."""

from __future__ import annotations

import numpy as np

from cell.obstacles import Cylinder
from services.vision.config import EventsConfig
from services.vision.pipeline import Features, Region
from services.vision.tracker import ChangeDetector, Detection, compare

CFG = EventsConfig(debounce_frames=3, move_limit_mm=5.0, match_radius_mm=60.0)
F = Features.from_measures(2800.0, 190.0, 60.0)


def det(x: float, y: float, name: str = "can") -> Detection:
    region = Region((0, 0, 1, 1), 1, (x, y), F, np.zeros((3, 2)), (x, y, 30.0), (x, y, 60, 60, 0.0))
    return Detection(name, 0.01, region, Cylinder((x, y), 60.0, 140.0, name=name))


def test_compare_reasons() -> None:
    a, b = det(0, 300), det(100, 250)
    assert compare([], [], CFG) is None
    assert compare([a], [], CFG) == "appeared"
    assert compare([], [a], CFG) == "removed"
    assert compare([det(2, 301)], [a], CFG) is None  # inside the limits: noise
    assert compare([det(12, 300)], [a], CFG) == "moved"
    assert compare([det(0, 300, "cube")], [a], CFG) == "moved"
    assert compare([a, b], [a], CFG) == "appeared"
    assert compare([a], [a, b], CFG) == "removed"
    assert compare([det(200, 400)], [a], CFG) == "appeared"  # too far to be the same object


def test_a_change_must_persist_for_n_frames_and_carries_the_first_frame_time() -> None:
    d = ChangeDetector(CFG)
    assert d.update([det(0, 300)], 1.0) is None
    assert d.update([det(1, 300)], 2.0) is None
    change = d.update([det(0, 301)], 3.0)
    assert change is not None and change.reason == "appeared" and change.frame_t == 1.0
    assert d.update([det(0, 300)], 4.0) is None  # no change any more


def test_noise_never_triggers() -> None:
    d = ChangeDetector(CFG)
    flicker = [[det(0, 300)], [], [det(0, 300)], [], [det(0, 300)], []]
    assert all(d.update(frame, float(t)) is None for t, frame in enumerate(flicker))
    assert d.reported == ()


def test_moved_and_removed() -> None:
    d = ChangeDetector(EventsConfig(debounce_frames=1))
    assert d.update([det(0, 300)], 0.0).reason == "appeared"
    assert d.update([det(20, 300)], 1.0).reason == "moved"
    assert d.update([], 2.0).reason == "removed"
    assert d.reported == ()


def test_a_candidate_that_changes_again_restarts_the_count() -> None:
    d = ChangeDetector(CFG)
    d.update([det(0, 300)], 0.0)
    d.update([det(0, 300)], 1.0)
    assert d.update([det(30, 300)], 2.0) is None  # moved while settling: start again
    assert d.update([det(30, 300)], 3.0) is None
    change = d.update([det(30, 300)], 4.0)
    assert change is not None and change.frame_t == 2.0


def test_objects_that_did_not_move_keep_their_reported_model() -> None:
    d = ChangeDetector(EventsConfig(debounce_frames=1))
    can = det(0, 300)
    d.update([can], 0.0)
    change = d.update([det(1.5, 300.5), det(120, 250, "cube")], 1.0)
    assert change is not None and change.reason == "appeared"
    assert change.detections[0] is can  # noise-shifted re-detection replaced by the old one
    assert change.detections[1].name == "cube"
