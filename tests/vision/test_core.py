"""VisionCore frame by frame on sim-rendered frames: events, all-clear, the arm's silhouette."""

from __future__ import annotations

import numpy as np
import pytest

from cell.obstacles import Box, Cylinder
from services.vision.config import VisionConfig
from services.vision.core import FrameResult, VisionCore
from services.vision.pipeline import FrameError
from sim.camera import Camera
from tests.vision.helpers import calibrated_core, feed

CAN = Cylinder(centre_mm=(60.0, 330.0), diameter_mm=60.0, height_mm=140.0, name="beer can upright")
BOX = Box(centre_mm=(-120.0, 250.0), size_mm=(110.0, 55.0, 35.0), name="matchbox flat")
ARM_OVER_CAN = (80.0, 15.0, 150.0)
"""Base 80°, shoulder 15°, elbow 150°: the forearm lies over the can at (60, 330)."""


def test_calibration_then_all_clear_on_the_empty_bench(cfg: VisionConfig, camera: Camera) -> None:
    core = calibrated_core(cfg, camera)
    first, *rest = feed(core, camera, [], 20, t0=100.0)
    assert first.all_clear and first.change is None
    assert not any(r.all_clear or r.change or r.detections for r in rest)  # noise never triggers
    assert all(r.dark_px < core.noise_level_px for r in rest)


def test_appear_move_remove(cfg: VisionConfig, camera: Camera) -> None:
    n = cfg.events.debounce_frames
    core = calibrated_core(cfg, camera)
    feed(core, camera, [], 1, t0=0.0)
    appear = feed(core, camera, [CAN, BOX], n, t0=10.0)
    assert [r.change for r in appear[:-1]] == [None] * (n - 1)
    change = appear[-1].change
    assert change is not None and change.reason == "appeared" and change.frame_t == 10.0
    assert sorted(d.name for d in change.detections) == ["beer can upright", "matchbox flat"]
    assert not core.all_clear

    moved_can = Cylinder(centre_mm=(80.0, 330.0), diameter_mm=60.0, height_mm=140.0, name=CAN.name)
    move = feed(core, camera, [moved_can, BOX], n, t0=20.0)
    assert move[-1].change is not None and move[-1].change.reason == "moved"
    assert move[-1].change.frame_t == 20.0

    still = feed(core, camera, [moved_can, BOX], 5, t0=30.0)
    assert all(r.change is None for r in still)

    gone = feed(core, camera, [], n, t0=40.0)
    last = gone[-1]
    assert (
        last.change is not None and last.change.reason == "removed" and last.change.detections == ()
    )
    assert last.all_clear and core.all_clear


def test_obstacles_stay_visible_under_the_arm(cfg: VisionConfig, camera: Camera) -> None:
    """With the arm's State known, its silhouette keeps the picture it hid: no false change."""
    core = calibrated_core(cfg, camera)
    feed(core, camera, [CAN, BOX], cfg.events.debounce_frames, t0=0.0)
    assert len(core.detector.reported) == 2
    u, v = np.rint(camera.calibration.mm_to_px(CAN.centre_mm)).astype(int)
    assert core.masker.mask(ARM_OVER_CAN)[v, u], "the arm must hide the can for this test"
    core.arm_state(ARM_OVER_CAN, now_s=0.0)
    over = feed(core, camera, [CAN, BOX], 6, t0=10.0, q_deg=ARM_OVER_CAN)
    assert all(r.arm_hidden_px > 0 and r.change is None for r in over)
    assert sorted(d.name for d in over[-1].detections) == ["beer can upright", "matchbox flat"]
    # A new object beside the arm is still seen while the arm is there.
    cube = Box(centre_mm=(-150.0, 380.0), size_mm=(70.0, 70.0, 70.0), name="cube")
    seen = feed(
        core, camera, [CAN, BOX, cube], cfg.events.debounce_frames, t0=20.0, q_deg=ARM_OVER_CAN
    )
    assert seen[-1].change is not None and seen[-1].change.reason == "appeared"
    assert "cube" in {d.name for d in seen[-1].change.detections}


def test_robot_entering_without_state_freezes_the_picture(
    cfg: VisionConfig, camera: Camera
) -> None:
    core = calibrated_core(cfg, camera)
    feed(core, camera, [], 1, t0=0.0)
    core.robot_entering(ARM_OVER_CAN, now_s=-10.0)  # a configuration too old to place the mask
    frozen = feed(core, camera, [CAN], 5, t0=10.0, q_deg=ARM_OVER_CAN)
    assert all(r.change is None and not r.detections for r in frozen)
    core.robot_leaving()
    after = feed(core, camera, [CAN], cfg.events.debounce_frames, t0=20.0)
    assert after[-1].change is not None and after[-1].change.frame_t == 20.0


def test_telemetry_lost_with_the_arm_in_view_holds_the_picture(
    cfg: VisionConfig, camera: Camera
) -> None:
    """STATE stops while the arm is over the bench (a lagging or dead controller link): the
    arm's own pixels must not become an obstacle (a phantom, seen in whole-cell runs); the
    picture is held until a fresh configuration places the mask again."""
    core = calibrated_core(cfg, camera)
    feed(core, camera, [], 1, t0=0.0)
    core.arm_state(ARM_OVER_CAN, now_s=-10.0)  # the last report, long stale at now_s = 0
    held = feed(core, camera, [], 6, t0=10.0, q_deg=ARM_OVER_CAN)
    assert all(r.change is None and not r.detections for r in held)
    core.arm_state(ARM_OVER_CAN, now_s=0.0)  # telemetry is back: the mask, and a live picture
    live = feed(core, camera, [BOX], cfg.events.debounce_frames, t0=20.0, q_deg=ARM_OVER_CAN)
    assert live[-1].change is not None
    assert [d.name for d in live[-1].change.detections] == ["matchbox flat"]


def test_telemetry_lost_with_the_arm_clear_of_the_field_leaves_the_picture_live(
    cfg: VisionConfig, camera: Camera
) -> None:
    core = calibrated_core(cfg, camera)
    park = (0.0, 0.0, 180.0)
    assert not core.masker.mask(park).any(), "park must be outside the camera's field"
    core.arm_state(park, now_s=-10.0)
    seen = feed(core, camera, [CAN], cfg.events.debounce_frames, t0=10.0, q_deg=park)
    assert seen[-1].change is not None and seen[-1].change.reason == "appeared"


def test_an_arm_of_unknown_pose_is_never_taken_for_an_obstacle(
    cfg: VisionConfig, camera: Camera
) -> None:
    """While the controller calibrates its angles say nothing: the arm, moving through the
    field, must not be reported; once calibrated telemetry comes the picture is live again
    around the masked arm and nothing of the arm is left in it."""
    core = calibrated_core(cfg, camera)
    feed(core, camera, [], 1, t0=0.0)
    sweep = [(b, 15.0, 150.0) for b in np.linspace(40.0, 120.0, 9)]
    for i, q in enumerate(sweep):
        core.arm_pose_unknown(now_s=0.0)
        (result,) = feed(core, camera, [], 1, t0=10.0 + i, q_deg=q)
        assert result.change is None and not result.detections
    core.arm_state(sweep[-1], now_s=0.0)
    after = feed(core, camera, [], 4, t0=30.0, q_deg=sweep[-1])
    assert all(r.change is None and not r.detections for r in after)


def test_bad_frames_change_nothing(cfg: VisionConfig, camera: Camera) -> None:
    core = calibrated_core(cfg, camera)
    feed(core, camera, [CAN], 1, t0=0.0)
    before = core.stats["frames"]
    with pytest.raises(FrameError, match="wrong-size"):
        core.process(np.zeros((120, 160), np.uint8), frame_t=1.0)
    with pytest.raises(FrameError, match="bad-type"):
        core.process(np.zeros((160, 256), np.int16), frame_t=1.0)
    assert core.stats["frames"] == before
    result = feed(core, camera, [CAN], cfg.events.debounce_frames - 1, t0=2.0)[-1]
    assert result.change is not None  # the debounce count went on across the bad frames


def test_wrong_size_during_the_scan_is_rejected(cfg: VisionConfig, camera: Camera) -> None:
    from services.vision.core import VisionCore, build_recogniser

    core = VisionCore(cfg, camera.calibration, build_recogniser(cfg))
    with pytest.raises(FrameError):
        core.process(np.zeros((10, 10), np.uint8), frame_t=0.0)
    assert core.reference is None


def test_obstacles_already_there_at_start_up_are_reported(
    cfg: VisionConfig, camera: Camera
) -> None:
    """The scenario may start with the bench occupied (scenarios/two_obstacles.toml)."""
    from services.vision.core import VisionCore, build_recogniser

    core = VisionCore(cfg, camera.calibration, build_recogniser(cfg))
    for i in range(cfg.camera.calibration_frames):
        assert core.process(camera.render([CAN, BOX]), frame_t=float(i)) is None
    results = feed(core, camera, [CAN, BOX], cfg.events.debounce_frames, t0=10.0)
    change = results[-1].change
    assert change is not None and change.reason == "appeared"
    assert sorted(d.name for d in change.detections) == ["beer can upright", "matchbox flat"]
    for d in change.detections:
        truth = CAN if d.name == CAN.name else BOX
        assert np.hypot(*(np.asarray(d.centre_mm) - truth.centre_mm)) < 5.0
    gone = feed(core, camera, [], cfg.events.debounce_frames, t0=20.0)
    assert gone[-1].change is not None and gone[-1].change.reason == "removed"
    assert gone[-1].all_clear


def test_a_moving_arm_is_covered_between_state_messages(cfg: VisionConfig, camera: Camera) -> None:
    """Frames lag the telemetry: the mask spans the last two States and the next one."""
    q0, q1, q2 = (70.0, 15.0, 150.0), (78.0, 15.0, 150.0), (86.0, 15.0, 150.0)
    core = calibrated_core(cfg, camera)
    core.arm_state(q0, now_s=0.0)
    core.arm_state(q1, now_s=0.0)
    moving = feed(core, camera, [], cfg.events.debounce_frames, t0=10.0, q_deg=q2)
    assert all(not r.detections and r.change is None for r in moving)
    # With only the last State the arm, 8° further on, sticks out of its mask: that part
    # touches the mask, so the leakage rule holds it (a phantom otherwise).
    lagging = calibrated_core(cfg, camera)
    lagging.arm_state(q1, now_s=0.0)
    (result,) = feed(lagging, camera, [], 1, t0=10.0, q_deg=q2)
    assert not result.detections
    assert result.arm_hidden_px > lagging.masker.mask(np.asarray(q1)).sum()


def _turn_back(core: VisionCore, camera: Camera) -> tuple[list[FrameResult], list[FrameResult]]:
    """The telemetry says the arm is moving on (70° → 80°, extrapolated to 90°) but it
    turned back to 62° (a new locus during a gap in the State messages, as recorded in a
    whole-cell run), so part of it shows outside the mask, for three frames; then the
    telemetry catches up and the arm holds still there for twelve.  The box stands apart."""
    reported, actual = ((70.0, 45.0, 146.0), (80.0, 45.0, 146.0)), (62.0, 45.0, 146.0)
    for q in reported:
        core.arm_state(q, now_s=0.0)
    lagging = feed(core, camera, [BOX], 3, t0=10.0, q_deg=actual)
    core.arm_state(actual, now_s=0.0)
    core.arm_state(actual, now_s=0.0)
    return lagging, feed(core, camera, [BOX], 12, t0=20.0, q_deg=actual)


def test_the_arm_outside_its_lagging_mask_is_never_remembered(
    cfg: VisionConfig, camera: Camera
) -> None:
    """The part outside the mask touches it, so it is held too: not reported, and not
    remembered, so no phantom appears when the mask later covers where it was seen."""
    lagging, holding = _turn_back(calibrated_core(cfg, camera), camera)
    for r in lagging:  # the box touches the extrapolated mask: held, not yet known
        assert {d.name for d in r.detections} <= {"matchbox flat"}, r.detections
    for r in holding:
        assert [d.name for d in r.detections] == ["matchbox flat"], r.detections


def test_without_the_leakage_rule_the_same_run_leaves_a_phantom(
    cfg: VisionConfig, camera: Camera, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The run above is a real test of the rule: with it switched off, the phantom comes."""
    import services.vision.core as core_module

    monkeypatch.setattr(core_module, "leakage", lambda dark, hidden: np.zeros_like(hidden))
    _, holding = _turn_back(calibrated_core(cfg, camera), camera)
    assert all(len(r.detections) == 2 for r in holding)


def test_an_obstacle_beside_the_arm_is_still_seen(cfg: VisionConfig, camera: Camera) -> None:
    """Leakage is only what touches the arm's silhouette: a box beside the still arm
    appears (and goes) as usual."""
    arm = (60.0, 20.0, 150.0)
    core = calibrated_core(cfg, camera)
    core.arm_state(arm, now_s=0.0)
    core.arm_state(arm, now_s=0.0)
    assert not feed(core, camera, [], 3, t0=10.0, q_deg=arm)[-1].detections
    seen = feed(core, camera, [BOX], cfg.events.debounce_frames, t0=20.0, q_deg=arm)
    assert [d.name for d in seen[-1].detections] == ["matchbox flat"]
    assert seen[-1].change is not None and seen[-1].change.reason == "appeared"


ARM_HALF_OVER_CAN = (67.0, 15.0, 150.0)
"""The forearm's silhouette covers about half of the can at (60, 330)."""


def _can_glides_away_under_the_arm(core: VisionCore, camera: Camera) -> list[FrameResult]:
    """The can is seen; the arm comes to rest over half of it; the can glides 120 mm away
    (5 mm a frame) while the arm stays; then frames of the can at rest at its new place."""
    n = core.cfg.events.debounce_frames
    feed(core, camera, [CAN], n, t0=0.0)
    for _ in range(2):
        core.arm_state(ARM_HALF_OVER_CAN, now_s=0.0)
    feed(core, camera, [CAN], 3, t0=10.0, q_deg=ARM_HALF_OVER_CAN)
    results = []
    for i in range(1, 25):
        at = Cylinder((CAN.centre_mm[0] - 5.0 * i, CAN.centre_mm[1]), 60.0, 140.0, name=CAN.name)
        results += feed(core, camera, [at], 1, t0=20.0 + i, q_deg=ARM_HALF_OVER_CAN)
    return results + feed(core, camera, [at], n + 2, t0=50.0, q_deg=ARM_HALF_OVER_CAN)


def test_a_can_gliding_away_from_under_the_arm_leaves_nothing_behind(
    cfg: VisionConfig, camera: Camera
) -> None:
    """The half of the can the arm covered is held from memory only while the visible half
    is still there; once that has gone, holding the rest would leave a phantom piece of the
    can in the arm's silhouette (the fault campaign's "unknown" objects 24–40 mm from a can
    that glided away)."""
    results = _can_glides_away_under_the_arm(calibrated_core(cfg, camera), camera)
    final = results[-1].detections
    assert [d.name for d in final] == ["beer can upright"], final
    assert abs(final[0].centre_mm[0] - (CAN.centre_mm[0] - 120.0)) < 10.0


def test_without_the_stale_memory_rule_the_glide_leaves_a_phantom(
    cfg: VisionConfig, camera: Camera, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The run above is a real test of the rule: with it switched off, a piece of the can
    stays behind under the arm."""
    import services.vision.core as core_module

    monkeypatch.setattr(core_module, "stale_memory", lambda memory, live, held: np.zeros_like(held))
    results = _can_glides_away_under_the_arm(calibrated_core(cfg, camera), camera)
    assert len(results[-1].detections) == 2, results[-1].detections


def test_an_arm_whose_reports_stop_while_it_heads_into_the_field_is_not_an_obstacle(
    cfg: VisionConfig, camera: Camera
) -> None:
    """Two reports 67 ms apart (the controller's reading times) show the base turning at
    60 °/s, still clear of the camera's field; then none for 0.7 s (a noisy serial line
    re-sending), and a frame shows the arm 38° further on, over the field: the picture is
    held (where its speed could have taken it), not the arm reported as an obstacle."""
    q0, q1 = (0.0, 15.0, 150.0), (4.0, 15.0, 150.0)
    now = (4.0 + 60.0 * 0.633, 15.0, 150.0)
    assert not core_mask(cfg, camera, q1).any() and core_mask(cfg, camera, now).any()
    n = cfg.events.debounce_frames
    core = calibrated_core(cfg, camera)
    core.arm_state(q0, now_s=0.0, read_t=100.0)
    core.arm_state(q1, now_s=0.067, read_t=100.067)
    late = [core.process(camera.render([], now), frame_t=1.0 + i, now_s=0.7) for i in range(n)]
    assert all(r is not None and r.change is None and not r.detections for r in late)
    # the same arm that stood still out of the field: the picture is live, the arm is seen
    still = calibrated_core(cfg, camera)
    still.arm_state(q1, now_s=0.0, read_t=100.0)
    still.arm_state(q1, now_s=0.067, read_t=100.067)
    seen = [still.process(camera.render([], now), frame_t=1.0 + i, now_s=0.7) for i in range(n)]
    assert seen[-1] is not None and seen[-1].detections


def core_mask(cfg: VisionConfig, camera: Camera, q: tuple[float, float, float]) -> np.ndarray:
    """The arm's silhouette at `q` in this camera's picture."""
    return calibrated_core(cfg, camera).masker.mask(q)
