"""The §8.4–8.6 experiments on the plant reproduce the shapes of the dissertation's figures.

Run with ``-s`` to see the tables (they are also in sim/PLANT.md, from bench/sim_bench.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.params import GRAVITY_M_S2, PlantParams
from sim.plant import breakaway_currents_a, steady_velocity

PARAMS = PlantParams()
SHOULDER_DEG = (0.0, 20.0, 30.0, 60.0, 80.0)


def no_spring_gravity_a(q2_deg: float, q3_deg: float) -> float:
    """The dissertation's expected D2g = B cos θ2 + A cos(θ2 + θ3 − 180°), as shoulder current."""
    m = PARAMS.masses
    b_nm = GRAVITY_M_S2 * 0.22 * (m.upper_arm_kg / 2 + m.forearm_kg + m.gripper_kg)
    a_nm = GRAVITY_M_S2 * 0.16 * (m.forearm_kg / 2 + m.gripper_kg)
    tau = b_nm * math.cos(math.radians(q2_deg)) + a_nm * math.cos(
        math.radians(q2_deg + q3_deg - 180.0)
    )
    motor = PARAMS.motors[1]
    return tau / (motor.gear_ratio * motor.torque_constant_nm_per_a)


@pytest.mark.parametrize("elbow_deg", [90.0, 180.0])
def test_static_test_shows_the_spring_below_45_degrees(elbow_deg: float) -> None:
    """Figs 8.13–8.22: gravity effect D2g against shoulder angle, spring cancelling it below 45°."""
    lsb_a = PARAMS.amplifier.motor_volts(0x81) / PARAMS.motors[1].resistance_ohm
    rows = []
    for q2 in SHOULDER_DEG:
        i_up, i_down = breakaway_currents_a(PARAMS, (0.0, q2, elbow_deg), joint=1)
        rows.append(
            (q2, (i_up + i_down) / 2, (i_up - i_down) / 2, no_spring_gravity_a(q2, elbow_deg))
        )
    print(f"\nStatic test, elbow {elbow_deg:.0f}°: shoulder  D2g mA  Fs mA  (no spring mA)")
    for q2, d2g, fs, expected in rows:
        print(f"    {q2:5.0f}°  {d2g * 1000:7.0f}  {fs * 1000:5.0f}  ({expected * 1000:5.0f})")
    d2g = np.array([r[1] for r in rows])
    fs = np.array([r[2] for r in rows])
    expected = np.array([r[3] for r in rows])
    below = np.asarray(SHOULDER_DEG) < 45.0
    # below 45° the spring takes a large part of the load: well under the spring-less prediction
    assert np.all(d2g[below] < expected[below] - 4 * lsb_a)
    # above 45° the measured gravity effect is the prediction within the DAC resolution
    np.testing.assert_allclose(d2g[~below], expected[~below], atol=1.5 * lsb_a)
    # the maximum lies between the two minima: rising to 30°, falling after 60°
    assert d2g[0] < d2g[2] and d2g[-1] < d2g[3]
    # static friction is the same everywhere (the shoulder's 1 N·m), within resolution
    friction_a = PARAMS.friction[1].static_nm / (
        PARAMS.motors[1].gear_ratio * PARAMS.motors[1].torque_constant_nm_per_a
    )
    np.testing.assert_allclose(fs, friction_a, atol=lsb_a)


def test_base_steady_velocity_falls_as_the_arm_goes_vertical() -> None:
    """Figs 8.26–8.27: base velocity at a constant drive, shoulder swept, elbow at 90° and 180°."""
    code = 0xB0  # ≈ 30 °/s at park, the drive of fig 8.25
    shoulder = (0.0, 30.0, 60.0, 90.0)
    table = {
        elbow: [
            steady_velocity(PARAMS, (-60.0, q2, elbow), joint=0, code=code, run_s=0.8, window_s=0.4)
            for q2 in shoulder
        ]
        for elbow in (90.0, 180.0)
    }
    print("\nBase motion test at DAC 0xB0: shoulder  v(elbow 90) v(elbow 180) °/s   i mA")
    for k, q2 in enumerate(shoulder):
        (v90, i90), (v180, i180) = table[90.0][k], table[180.0][k]
        print(f"    {q2:4.0f}°  {v90:6.1f} {v180:6.1f}   {i90 * 1000:5.0f} {i180 * 1000:5.0f}")
    v180 = np.array([v for v, _ in table[180.0]])
    v90 = np.array([v for v, _ in table[90.0]])
    i180 = np.array([i for _, i in table[180.0]])
    assert 25.0 < v180[0] < 35.0
    assert np.all(np.diff(v180) < 0)  # elbow straight: slower at every step towards vertical
    assert v180[-1] < 0.8 * v180[0]
    assert v90[-1] < v90[0]
    assert v180[-1] < v90[-1]  # "especially θ3": the straight elbow unbalances the base most
    assert np.all(
        np.diff(i180) > 0
    )  # the current to keep moving rises with the friction (fig 8.25)


def test_shoulder_and_elbow_speeds_do_not_depend_on_the_base() -> None:
    """§8.6a(ii): joints 2 and 3 'performed as expected', unaffected by the base configuration."""
    speeds = [
        steady_velocity(PARAMS, (q1, 60.0, 150.0), joint=2, code=0xA8, run_s=0.6, window_s=0.2)[0]
        for q1 in (-90.0, 0.0, 90.0)
    ]
    assert max(speeds) - min(speeds) < 0.5


def test_steady_current_is_the_friction_torque_over_the_torque_constant() -> None:
    """§8.4ii: at constant velocity the motor current carries the friction torque (Fc + b·ω)."""
    from sim.plant import Plant

    v_deg_s, i_a = steady_velocity(PARAMS, (-60.0, 0.0, 180.0), joint=0, code=0xB0)
    friction = PARAMS.friction[0]
    tilt_nm = abs(Plant(dataclasses.replace(PARAMS, start_deg=(0.0, 0.0, 180.0))).tilt_moment_nm)
    torque_nm = (
        friction.coulomb_nm
        + PARAMS.base_load.per_nm * tilt_nm
        + friction.viscous_nm_s_per_rad * math.radians(v_deg_s)
    )
    motor = PARAMS.motors[0]
    assert i_a == pytest.approx(
        torque_nm / (motor.gear_ratio * motor.torque_constant_nm_per_a), rel=0.02
    )
    # and the voltage balance of §8.4ii: V = R·i + k·N·ω
    volts = PARAMS.amplifier.motor_volts(0xB0)
    back_emf = motor.torque_constant_nm_per_a * motor.gear_ratio * math.radians(v_deg_s)
    assert volts == pytest.approx(motor.resistance_ohm * i_a + back_emf, rel=1e-3)
