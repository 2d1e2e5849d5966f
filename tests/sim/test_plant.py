"""The plant: kinematics from cell.robot, energy, stability, stops, switches, encoders, jams."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cell.robot import COUNTS_PER_DEG, PARK_DEG, elbow_and_foretip
from sim.params import GRAVITY_M_S2, CurrentSensorParams, JointRangeParams, PlantParams
from sim.plant import Plant


def quiet(**changes: object) -> PlantParams:
    """Default parameters without current noise and with the encoder zero at 0°."""
    base = PlantParams(
        current=CurrentSensorParams(noise_a=0.0), joints=JointRangeParams(random_zero=False)
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def masses(plant: Plant) -> np.ndarray:
    m = plant.params.masses
    return np.array([m.upper_arm_kg, m.forearm_kg, m.gripper_kg])


def points_m(q_deg: np.ndarray) -> np.ndarray:
    """The model's three mass points from cell.robot, in metres. Shape (n, 3, 3)."""
    elbow, foretip = elbow_and_foretip(q_deg)
    return np.stack([elbow / 2, (elbow + foretip) / 2, foretip], axis=1) / 1000.0


def test_starts_at_park_and_mass_points_follow_cell_robot() -> None:
    plant = Plant(quiet(start_deg=(20.0, 35.0, 120.0)))
    elbow, foretip = elbow_and_foretip(np.array([20.0, 35.0, 120.0]))
    pts = plant.mass_points_mm()
    np.testing.assert_allclose(pts[0], elbow[0] / 2)
    np.testing.assert_allclose(pts[2], foretip[0])
    assert Plant().q_deg == PARK_DEG


@pytest.mark.parametrize("q_deg", [(0.0, 0.0, 180.0), (40.0, 60.0, 110.0), (-120.0, -20.0, 150.0)])
def test_dynamics_agree_with_cell_robot_kinematics(q_deg: tuple[float, float, float]) -> None:
    """Kinetic energy and gravity torques equal finite differences of cell.robot's kinematics."""
    plant = Plant(quiet(start_deg=q_deg))
    qd_rad_s = np.array([0.3, -0.5, 0.7])
    q = np.radians(q_deg)
    mass, _, gravity, _, potential = plant._arm(q, qd_rad_s)
    m = masses(plant)

    h = 1e-6
    qs = np.degrees(np.stack([q - qd_rad_s * h, q + qd_rad_s * h]))
    v = (points_m(qs)[1] - points_m(qs)[0]) / (2 * h)  # point velocities (3, 3)
    tail = plant.params.masses
    base_only = (
        plant.params.masses.base_inertia_kg_m2 + tail.tail_kg * (tail.tail_behind_mm / 1000) ** 2
    )
    expected_kinetic = 0.5 * float(m @ np.sum(v**2, axis=1)) + 0.5 * base_only * qd_rad_s[0] ** 2
    reflected = plant._reflected
    kinetic = 0.5 * qd_rad_s @ (mass - np.diag(reflected)) @ qd_rad_s
    assert kinetic == pytest.approx(expected_kinetic, rel=1e-6)

    assert potential == pytest.approx(GRAVITY_M_S2 * float(m @ points_m(np.array(q_deg))[0, :, 2]))
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        z = points_m(np.degrees(np.stack([q - dq, q + dq])))[:, :, 2]
        expected = GRAVITY_M_S2 * float(m @ (z[1] - z[0])) / (2 * h)
        assert gravity[j] == pytest.approx(expected, abs=1e-6)


def test_velocity_terms_conserve_energy_without_friction_or_motors() -> None:
    """With friction, spring, base load and motors removed the rigid body conserves energy.

    The drift must shrink with the step (first order, semi-implicit Euler): wrong
    Coriolis or centripetal terms would leave a drift that does not.
    """
    from sim.params import BaseLoadParams, FrictionParams, MotorParams, SpringParams

    no_friction = FrictionParams(0.0, 0.0, 0.0)
    free_motor = MotorParams(torque_constant_nm_per_a=1e-12, rotor_inertia_kg_m2=0.0)
    params = quiet(
        friction=(no_friction,) * 3,
        motors=(free_motor,) * 3,
        spring=SpringParams(peak_nm=0.0),
        base_load=BaseLoadParams(per_nm=0.0),
        start_deg=(0.0, 60.0, 140.0),
    )
    drift = []
    for h in (1e-4, 1e-5):
        plant = Plant(params)
        plant._qd = np.array([1.0, 0.5, -0.5])
        e0 = plant.energy_j
        for _ in range(round(0.04 / h)):
            plant.step(h)
        assert plant.q_deg[2] < 137.0  # it really moved, fast
        drift.append(abs(plant.energy_j - e0))
    assert drift[0] < 3e-4 * abs(e0)
    assert drift[1] < 0.2 * drift[0]


@pytest.mark.parametrize("start", [(0.0, 0.0, 180.0), (30.0, 60.0, 120.0), (-100.0, 90.0, 100.0)])
def test_zero_drive_never_gains_energy_and_stays_finite(start: tuple[float, float, float]) -> None:
    plant = Plant(quiet(start_deg=start))
    plant._qd = np.array([0.8, -0.6, 0.9])  # start moving, then coast with zero drive
    energies = [plant.energy_j]
    for _ in range(1500):
        plant.step(0.001)
        energies.append(plant.energy_j)
    e = np.asarray(energies)
    assert np.all(np.isfinite(e))
    assert np.all(np.diff(e) <= 1e-6), f"energy grew by {np.diff(e).max()} J"
    assert e[-1] < e[0]
    # back-EMF braking: an unpowered arm only creeps (the shoulder sinks to where the spring holds)
    assert max(abs(v) for v in plant.qd_deg_s) < 8.0


def test_random_drive_is_stable_and_within_the_stops() -> None:
    rng = np.random.default_rng(7)
    plant = Plant(PlantParams(), seed=3)
    stops = plant.params.joints
    for _ in range(40):
        plant.set_dacs(tuple(int(c) for c in rng.integers(0, 256, 3)))
        plant.step(0.1)
        q = np.asarray(plant.q_deg)
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(plant.currents_a))
        assert np.all(q >= np.asarray(stops.lower_deg) - stops.stop_beyond_deg - 1e-9)
        assert np.all(q <= np.asarray(stops.upper_deg) + stops.stop_beyond_deg + 1e-9)
        assert max(abs(v) for v in plant.qd_deg_s) < 150.0


def test_full_drive_speeds_are_tens_of_degrees_per_second() -> None:
    for joint in range(3):
        plant = Plant(quiet(start_deg=(0.0, 30.0, 135.0)))
        for other in {0, 1, 2} - {joint}:
            plant.jam(other)
        dacs = [0x80] * 3
        dacs[joint] = 0xFF
        plant.set_dacs(dacs)
        plant.step(0.4)
        speed = plant.qd_deg_s[joint]
        print(f"joint {joint}: {speed:.1f} deg/s at full drive")
        assert 30.0 < speed < 120.0


def test_spring_lifts_the_unpowered_arm_from_park_until_stiction_holds_it() -> None:
    """§3.6: with no drive in the park configuration the spring lifts the arm.

    It creeps (back-EMF braking) towards the angle where the spring's excess over gravity
    has fallen to the shoulder's static friction, and slows down all the way.
    """
    plant = Plant(quiet(physics_dt_s=0.005))  # 5 ms steps: 20 simulated seconds, quickly
    speeds = []
    for _ in range(10):
        plant.step(2.0)
        speeds.append(plant.qd_deg_s[1])
    q = plant.q_deg
    assert 3.0 < q[1] < 30.0
    assert q[0] == 0.0 and q[2] == 180.0  # base and elbow held by static friction
    assert all(a > b for a, b in zip(speeds, speeds[1:], strict=False)) and speeds[-1] < 0.2
    q_rad = np.radians(q)
    excess_nm = plant._spring_torque(q_rad[1]) - plant._arm(q_rad, np.zeros(3))[2][1]
    assert excess_nm == pytest.approx(plant.params.friction[1].static_nm, abs=0.15)


def test_static_friction_holds_small_drive_without_chatter() -> None:
    plant = Plant(quiet(start_deg=(0.0, 60.0, 150.0)))
    plant.jam(1)
    plant.jam(2)
    plant.set_dacs((0x84, 0x80, 0x80))  # 0.75 V: below the base's breakaway
    counts = set()
    for _ in range(500):
        plant.step(0.001)
        counts.add(plant.encoder_counts[0])
        assert plant.qd_deg_s[0] == 0.0
    assert counts == {0}
    plant.set_dacs((0xA0, 0x80, 0x80))
    plant.step(0.5)
    assert plant.qd_deg_s[0] > 5.0


def test_hard_stop_and_limit_switch_at_the_upper_end() -> None:
    plant = Plant(quiet(start_deg=(140.0, 0.0, 180.0)))
    plant.jam(1)
    assert plant.limit_switches == (False, False, True)  # park: elbow at its 180° switch
    plant.set_dacs((0xFF, 0x80, 0x80))
    plant.step(1.0)
    assert plant.q_deg[0] == pytest.approx(152.0)  # end stop 2° past the limit
    assert plant.qd_deg_s[0] == 0.0
    assert plant.limit_switches[0]
    stalled = plant.true_currents_a[0]
    assert stalled == pytest.approx(plant.params.amplifier.motor_volts(0xFF) / 8.0, rel=1e-3)
    plant.set_dacs((0x00, 0x80, 0x80))  # the stop does not hold it back the other way
    plant.step(0.5)
    assert plant.q_deg[0] < 140.0 and not plant.limit_switches[0]


def test_encoders_count_per_degree_and_wrap() -> None:
    plant = Plant(quiet(start_deg=(10.0, -20.0, 100.0)))
    assert plant.encoder_counts == (800, (-20 * 83) % 65536, 8000)
    random_zero = Plant(PlantParams(), seed=5).encoder_counts
    assert random_zero == Plant(PlantParams(), seed=5).encoder_counts
    assert random_zero != Plant(PlantParams(), seed=6).encoder_counts
    assert all(0 <= c < 65536 for c in random_zero)
    assert COUNTS_PER_DEG == plant.params.joints.counts_per_deg


def test_seeded_runs_are_deterministic() -> None:
    def run(seed: int) -> tuple[object, ...]:
        plant = Plant(PlantParams(), seed=seed)
        plant.set_dacs((0xB0, 0x90, 0x70))
        plant.step(0.5)
        return plant.q_deg, plant.currents_a, plant.encoder_counts

    assert run(1) == run(1)
    assert run(1)[1] != run(2)[1]


def test_jammed_joint_stops_while_its_current_climbs() -> None:
    """§7.4: the gear train jammed during a move: the joint stops and its current rises to stall."""
    plant = Plant(quiet(start_deg=(-30.0, 0.0, 180.0)))
    plant.set_dacs((0xC0, 0x80, 0x80))
    plant.step(0.5)
    moving = plant.true_currents_a[0]
    assert plant.qd_deg_s[0] > 20.0
    plant.jam(0)
    at_jam = plant.q_deg[0]
    plant.step(0.05)
    assert plant.q_deg[0] == at_jam and plant.qd_deg_s[0] == 0.0
    stall = plant.params.amplifier.motor_volts(0xC0) / plant.params.motors[0].resistance_ohm
    assert plant.true_currents_a[0] == pytest.approx(stall, rel=1e-3)
    assert plant.true_currents_a[0] > 3 * moving
    plant.jam(0, False)
    plant.step(0.2)
    assert plant.q_deg[0] > at_jam


def test_current_noise_and_low_pass() -> None:
    raw = Plant(PlantParams(), seed=1)
    filtered = Plant(
        dataclasses.replace(PlantParams(), current=CurrentSensorParams(0.04, 0.01)), seed=1
    )
    samples = {"raw": [], "filtered": []}
    for _ in range(1000):
        raw.step(0.001)
        filtered.step(0.001)
        samples["raw"].append(raw.currents_a[0])
        samples["filtered"].append(filtered.currents_a[0])
    assert np.std(samples["raw"]) == pytest.approx(0.04, rel=0.15)
    assert np.std(samples["filtered"][200:]) < 0.4 * np.std(samples["raw"])


@pytest.mark.parametrize(
    "dacs",
    [(0x80, 0x80), (0x80, 0x80, 256), (0x80, -1, 0x80), (0x80, 0x80, 1.5), (True, 0x80, 0x80)],
)
def test_bad_dacs_raise_and_change_nothing(dacs: tuple[object, ...]) -> None:
    plant = Plant()
    plant.set_dacs((0x90, 0x80, 0x80))
    with pytest.raises(ValueError, match="dacs"):
        plant.set_dacs(dacs)  # type: ignore[arg-type]
    assert plant.dacs == (0x90, 0x80, 0x80)


def test_bad_steps_joints_and_params_raise() -> None:
    plant = Plant()
    for dt in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError):
            plant.step(dt)
    with pytest.raises(ValueError):
        plant.jam(3)
    with pytest.raises(ValueError, match="start_deg"):
        PlantParams(start_deg=(0.0, 0.0, 200.0))
    assert plant.t_s == 0.0


def test_params_from_mapping_overrides_and_rejects_unknown_keys() -> None:
    params = PlantParams.from_mapping(
        {
            "spring": {"peak_nm": 5},
            "friction": [{}, {"static_nm": 2.0}, {}],
            "start_deg": [10, 20, 150],
        }
    )
    assert params.spring.peak_nm == 5.0
    assert params.friction[1].static_nm == 2.0 and params.friction[0] == PlantParams().friction[0]
    assert params.start_deg == (10.0, 20.0, 150.0)
    with pytest.raises(ValueError, match=r"\[plant\] unknown key\(s\) 'sprung'"):
        PlantParams.from_mapping({"sprung": {}})
    with pytest.raises(ValueError, match=r"plant.friction\[1\]"):
        PlantParams.from_mapping({"friction": [{}, {"coulomb_nm": 9.0}, {}]})
    with pytest.raises(ValueError, match="plant.physics_dt_s must be a number"):
        PlantParams.from_mapping({"physics_dt_s": "fast"})


def test_amplifier_current_limit_clips_plugging_on_reversal() -> None:
    plant = Plant(quiet(start_deg=(-100.0, 0.0, 180.0)))
    plant.set_dacs((0xFF, 0x80, 0x80))
    plant.step(1.0)  # full speed
    plant.set_dacs((0x00, 0x80, 0x80))  # full reverse: back-EMF + supply would drive ~6 A
    peak = 0.0
    for _ in range(100):
        plant.step(0.001)
        peak = max(peak, abs(plant.true_currents_a[0]))
    assert peak == pytest.approx(plant.params.amplifier.current_limit_a)
    assert plant.qd_deg_s[0] < 0.0  # it did reverse


def test_tail_balances_the_horizontal_arm_and_not_the_vertical_one() -> None:
    """§8.6a(ii): balanced at the base with the arm extended; unbalanced when vertical."""
    park = Plant(quiet()).tilt_moment_nm
    vertical = Plant(quiet(start_deg=(0.0, 90.0, 180.0))).tilt_moment_nm
    folded = Plant(quiet(start_deg=(0.0, 90.0, 90.0))).tilt_moment_nm
    assert abs(park) < 0.1
    assert vertical < folded < -1.0  # the tail pulls back; the folded forearm offsets a little


def test_steps_are_split_into_physics_sub_steps() -> None:
    a, b = Plant(quiet()), Plant(quiet())
    for plant in (a, b):
        plant.set_dacs((0xC0, 0xA0, 0x90))
    a.step(0.0025)  # three sub-steps of 0.833 ms
    b.step(0.0)
    assert a.t_s == pytest.approx(0.0025) and b.t_s == 0.0
    for _ in range(3):
        b.step(0.0025 / 3)
    np.testing.assert_allclose(a.q_deg, b.q_deg, atol=1e-12)
