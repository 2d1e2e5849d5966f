"""Collision truth: contacts against the exact (margin-free) arm, and the plant jams on them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cell.collision import clearance_mm
from cell.obstacles import Box, Cylinder, Sphere
from cell.robot import RobotModel
from sim.params import CurrentSensorParams, PlantParams
from sim.plant import Plant
from sim.truth import BENCH_NAME, PHYSICAL_MODEL, CollisionTruth, motion_bound_mm

CAN = Cylinder(
    (0.0, 310.0), 66.0, math.inf, name="beer-can"
)  # §6.6, unknown height: reaches up to the arm


def quiet(start_deg: tuple[float, float, float]) -> PlantParams:
    return dataclasses.replace(
        PlantParams(), start_deg=start_deg, current=CurrentSensorParams(noise_a=0.0)
    )


def test_physical_model_is_the_planning_model_without_the_margin() -> None:
    planning = RobotModel()
    assert PHYSICAL_MODEL.upper_arm_radius_mm == planning.upper_arm_radius_mm - 10.0
    assert PHYSICAL_MODEL.forearm_radius_mm == planning.forearm_radius_mm - 10.0
    assert PHYSICAL_MODEL.gripper_radius_mm == planning.gripper_radius_mm - 10.0
    # a pose 5 mm clear of the can: the planner would call it a collision, the world does not
    truth = CollisionTruth([CAN])
    q = None
    for q1 in np.arange(65.0, 90.0, 0.1):
        if 4.0 < truth.clearances_mm((q1, 0.0, 180.0))["beer-can"] < 6.0:
            q = (float(q1), 0.0, 180.0)
            break
    assert q is not None
    assert clearance_mm(np.array(q), [CAN], planning)[0] < 0.0
    assert truth.check(0.0, q) == [] and truth.contacts == []


def test_base_swept_into_the_can_jams_the_arm_records_the_contact_and_the_current_climbs() -> None:
    truth = CollisionTruth([CAN])
    plant = Plant(quiet((30.0, 0.0, 180.0)), truth=truth)
    plant.set_dacs((0xC0, 0x80, 0x80))
    plant.step(0.5)
    moving_a = plant.true_currents_a[0]
    plant.step(1.2)
    assert len(truth.contacts) == 1
    contact = truth.contacts[0]
    assert contact.obstacle == "beer-can"
    assert 0.0 <= contact.depth_mm < 1.0  # caught within one 1 ms step
    assert 60.0 < contact.q_deg[0] < 90.0 and 0.5 < contact.t_s < 2.0
    assert plant.jammed[0] and plant.qd_deg_s[0] == 0.0
    assert plant.q_deg[0] == pytest.approx(contact.q_deg[0], abs=0.1)
    stall_a = plant.params.amplifier.motor_volts(0xC0) / plant.params.motors[0].resistance_ohm
    assert plant.true_currents_a[0] == pytest.approx(stall_a, rel=1e-3)
    assert plant.true_currents_a[0] > 5 * moving_a
    assert truth.max_depth_mm["beer-can"] < 1.0  # the jam held the arm at the surface

    plant.set_dacs((0x40, 0x80, 0x80))  # back away: the block only stops motion into the can
    plant.step(0.5)
    assert plant.q_deg[0] < contact.q_deg[0] - 5.0
    assert not plant.jammed[0] and truth.touching == {}
    assert len(truth.contacts) == 1


def test_collision_free_motion_records_nothing() -> None:
    truth = CollisionTruth([CAN, Box((250.0, -200.0), (60.0, 60.0, 100.0), name="box")])
    plant = Plant(quiet((-60.0, 20.0, 150.0)), truth=truth)
    plant.set_dacs((0xD0, 0x90, 0x80))
    plant.step(2.0)
    assert plant.q_deg[0] > 10.0  # it travelled
    assert truth.contacts == [] and not any(plant.jammed)
    assert truth.exact_evaluations < 2000 * 3 / 4  # the motion bound spared most exact checks


def test_bench_contact_is_named_bench() -> None:
    truth = CollisionTruth([])
    plant = Plant(quiet((0.0, 0.0, 90.0)), truth=truth)  # forearm hanging down
    plant.jam(0)
    plant.set_dacs((0x80, 0x40, 0x80))  # shoulder down: the gripper meets the bench
    plant.step(2.0)
    assert [c.obstacle for c in truth.contacts] == [BENCH_NAME]
    assert plant.q_deg[1] > -30.0 and plant.qd_deg_s[1] == 0.0
    assert CollisionTruth([], include_bench=False).check(0.0, plant.q_deg) == []


def test_cached_bounds_never_miss_a_contact() -> None:
    """On a random walk grazing two obstacles, check() agrees with exact clearances every step."""
    obstacles = [CAN, Sphere((200.0, 150.0, -50.0), 40.0, name="ball")]
    truth = CollisionTruth(obstacles)
    rng = np.random.default_rng(3)
    q = np.array([55.0, 0.0, 170.0])
    touching_steps = 0
    for k in range(400):
        q = np.clip(
            q + rng.normal(0.0, 0.3, 3) + (0.08, 0.0, -0.04), (-150, -30, 90), (150, 110, 180)
        )
        truth.check(k * 0.001, tuple(q))
        exact = {name for name, gap in truth.clearances_mm(tuple(q)).items() if gap <= 0.0}
        assert set(truth.touching) == exact
        touching_steps += bool(exact)
    assert touching_steps > 10
    assert len(truth.contacts) >= 1


def test_motion_bound_is_an_upper_bound_on_point_motion() -> None:
    from cell.robot import link_points

    rng = np.random.default_rng(5)
    for _ in range(200):
        q = rng.uniform((-150, -30, 90), (150, 110, 180))
        dq = rng.normal(0.0, 2.0, 3)
        moved = np.linalg.norm(link_points(q + dq) - link_points(q), axis=-1).max()
        assert moved <= motion_bound_mm(dq) + 1e-9


def test_removing_the_obstacle_ends_the_contact_and_bad_input_raises() -> None:
    truth = CollisionTruth([CAN])
    q = (90.0, 0.0, 180.0)
    assert [c.obstacle for c in truth.check(0.0, q)] == ["beer-can"]
    assert truth.check(0.001, q) == []  # same episode
    truth.set_obstacles([])
    assert truth.check(0.002, q) == [] and truth.depth_mm == 0.0
    truth.set_obstacles([CAN])
    assert len(truth.check(0.003, q)) == 1  # a new episode
    assert len(truth.contacts) == 2
    unnamed = CollisionTruth([Sphere((0.0, 380.0, 0.0), 20.0)])
    assert unnamed.check(0.0, q)[0].obstacle == "obstacle-0"
    for bad in ((1.0, 2.0), (0.0, math.nan, 180.0)):
        with pytest.raises(ValueError):
            truth.check(0.0, bad)


def test_a_gliding_obstacle_keeps_a_shifted_cache_and_is_still_caught() -> None:
    """A can slides onto the arm at rest, updated every step: few exact checks, contact found."""
    truth = CollisionTruth([CAN])
    q = (60.0, 0.0, 180.0)
    truth.check(0.0, q)
    by_check = 0
    x_mm = 0.0
    for k in range(1, 400):
        x_mm += 0.5  # towards the arm at 0.5 mm per step
        truth.set_obstacles([dataclasses.replace(CAN, centre_mm=(x_mm, 310.0))])
        before = truth.exact_evaluations
        truth.check(k * 0.001, q)
        by_check += truth.exact_evaluations - before
        exact = truth.clearances_mm(q)["beer-can"]
        assert ("beer-can" in truth.touching) == (exact <= 0.0)
        if truth.contacts:
            break
    assert [c.obstacle for c in truth.contacts] == ["beer-can"]
    assert by_check < k / 2  # far from the arm the shifted cache spares the exact checks


def test_an_arm_jammed_in_contact_costs_no_exact_check_per_step() -> None:
    """In contact the plant holds the arm still: its cached clearance stands, so the sim keeps
    real time (an exact check every 1 ms step halved its speed and it stopped answering G64)."""
    truth = CollisionTruth([CAN])
    plant = Plant(quiet((30.0, 0.0, 180.0)), truth=truth)
    plant.set_dacs((0xC0, 0x80, 0x80))
    plant.step(1.7)
    assert truth.contacts and plant.jammed[0]
    before = truth.exact_evaluations
    plant.step(0.5)
    assert truth.exact_evaluations - before < 10
    assert truth.depth_mm > 0.0  # still in contact, still known
