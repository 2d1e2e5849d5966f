"""Every physical constant of the simulated RM-501 in one place, each with its source.

The dissertation identified the dynamics only in shape (§8.5–8.6, figs 8.13–8.27 are
plots, and the OCR keeps their axes, not their data), so most numbers are engineering
estimates chosen so that the model reproduces what the experiments found:

* shoulder and base currents of a few hundred mA in the static and motion tests
  (figs 8.3–8.25 are drawn on ±300 mA axes);
* the balance spring lifts the unpowered arm out of the park pose (§3.6) and cancels
  gravity below θ2 ≈ 45° as ``C·cos 2θ2`` (§8.6a(i));
* the base runs slower as the arm goes vertical, most of all with the elbow straight
  (figs 8.25–8.27, §8.6a(ii)), because the motor tail is no longer balanced by the arm;
* joint speeds of tens of degrees per second at full drive (§8.7: the base swept 280°
  in 4.1–4.4 s, the shoulder 100° in 1.7–1.9 s).

Units: SI inside (kg, m, N·m, rad/s, V, A, Ω, H) except where a name says mm or deg.
Joint torques and frictions are at the joint (after the gearbox).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Self

from cell.robot import COUNTS_PER_DEG, LOWER_DEG, PARK_DEG, UPPER_DEG
from protocol.tomlconfig import override

GRAVITY_M_S2 = 9.81

Triple = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class MassParams:
    """Link masses as point masses at the link centres (fig 8.1), plus the motor tail.

    Args:
        upper_arm_kg: link L1, centre of mass at L1/2 (estimate for a cast-aluminium arm).
        forearm_kg: link L2 with the wrist motors, centre of mass at L2/2 (estimate).
        gripper_kg: gripper plus the 2 lb (0.9 kg) end-effector load of the §8.4 tests,
            at the fore-tip.
        tail_kg: the motor tail behind the base axis (§3.6 "heavy motors within a tail").
        tail_behind_mm: its distance behind the base axis.  With the defaults the tail
            balances the horizontal arm at park within 1 % (§8.6a(ii): "when the arm was
            extended horizontally the whole unit was balanced at the base joint").
        base_inertia_kg_m2: the turntable and shoulder housing about Z (estimate).
    """

    upper_arm_kg: float = 1.2
    forearm_kg: float = 1.0
    gripper_kg: float = 0.9
    tail_kg: float = 5.2
    tail_behind_mm: float = 150.0
    base_inertia_kg_m2: float = 0.05


@dataclass(frozen=True, slots=True)
class SpringParams:
    """The shoulder's balance spring (§3.6, §8.6a(i)).

    Torque lifting the arm: ``peak_nm · cos(90° · θ2 / cutoff_deg)`` below the cutoff,
    zero above; with the default 45° cutoff this is the dissertation's ``C·cos 2θ2``.

    Args:
        peak_nm: C, the torque at θ2 = 0.  §8.6a says C ≈ B (the shoulder gravity
            constant, 5.4 N·m here); §3.6 says the unpowered arm rises from park, which
            needs C > B + A + static friction (5.4 + 2.2 + 1.0 N·m), so 9 N·m.
        cutoff_deg: the spring is slack above this shoulder angle.
    """

    peak_nm: float = 9.0
    cutoff_deg: float = 45.0


@dataclass(frozen=True, slots=True)
class FrictionParams:
    """Friction of one joint at the joint side (§8.4i: static; §8.4ii: Coulomb + viscous).

    Args:
        static_nm: torque that must be exceeded before a stationary joint moves.
        coulomb_nm: kinetic friction while moving (below static: no chatter at breakaway).
        viscous_nm_s_per_rad: mechanical viscous damping (the back-EMF damping is separate).
        stribeck_deg_s: speed over which friction falls from static to Coulomb
            (``F_c + (F_s − F_c)·exp(−(v/v_s)²)``), so a slow creep is caught by stiction.
    """

    static_nm: float
    coulomb_nm: float
    viscous_nm_s_per_rad: float
    stribeck_deg_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0 <= self.coulomb_nm <= self.static_nm:
            raise ValueError(
                f"need 0 <= coulomb_nm <= static_nm, got {self.coulomb_nm}, {self.static_nm}"
            )
        if self.viscous_nm_s_per_rad < 0 or not self.stribeck_deg_s > 0:
            raise ValueError("need viscous_nm_s_per_rad >= 0 and stribeck_deg_s > 0")


@dataclass(frozen=True, slots=True)
class BaseLoadParams:
    """Base friction rising with the unbalanced load on the base gearbox (§8.6a(ii)).

    Both the static and the Coulomb friction of the base grow by
    ``per_nm · |M_tilt|``, where ``M_tilt = g·(Σ m·r − m_tail·d_tail)`` is the moment
    about the base bearing of the arm's masses (radius r in front of the axis) and the
    tail behind it.  Zero at park, largest with the arm vertical and the elbow straight.

    Args:
        per_nm: friction torque per N·m of tilting moment (estimate: a 300:1 gearbox that
            binds under load; sized so fig 8.27's velocity drop is about a third).
    """

    per_nm: float = 0.7


@dataclass(frozen=True, slots=True)
class MotorParams:
    """A permanent-magnet DC motor and its gearbox (one joint).

    Args:
        torque_constant_nm_per_a: k_t, equal to the back-EMF constant in V·s/rad
            (estimate for a ~30 W motor).
        resistance_ohm: armature resistance.
        inductance_h: armature inductance (current lags the voltage by L/R ≈ 0.4 ms).
        rotor_inertia_kg_m2: rotor inertia (reflected to the joint as N²·J; it dominates
            the link inertia).
        gear_ratio: N, motor turns per joint turn.
    """

    torque_constant_nm_per_a: float = 0.06
    resistance_ohm: float = 8.0
    inductance_h: float = 3.0e-3
    rotor_inertia_kg_m2: float = 1.5e-5
    gear_ratio: float = 300.0

    def __post_init__(self) -> None:
        for name in ("torque_constant_nm_per_a", "resistance_ohm", "gear_ratio"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.inductance_h < 0 or self.rotor_inertia_kg_m2 < 0:
            raise ValueError("inductance_h and rotor_inertia_kg_m2 must be >= 0")


@dataclass(frozen=True, slots=True)
class AmplifierParams:
    """DAC and servo amplifier (§3.5, §3.2).

    The DAC is 8-bit offset binary: 0x80 is 0 V, 0x00 is −10 V, 0xFF is +9.92 V.  The
    amplifier multiplies by `gain_v_per_v`, saturates at the ±24 V supply of §3.2, and
    limits the motor current (the amplifiers were redesigned "to supply a smaller current",
    §3.2): without a limit, full reverse drive at full speed would plug the motor with
    twice the stall current.

    Args:
        dac_full_scale_v: DAC output at code 0x00 (negated).
        gain_v_per_v: amplifier voltage gain.
        supply_v: motor voltage saturation.
        current_limit_a: the amplifier's current limit (default: the full-drive stall
            current of the default motors, 24 V / 8 Ω, so only plugging is clipped).
    """

    dac_full_scale_v: float = 10.0
    gain_v_per_v: float = 2.4
    supply_v: float = 24.0
    current_limit_a: float = 3.0

    def __post_init__(self) -> None:
        if not (self.dac_full_scale_v > 0 and self.supply_v > 0 and self.current_limit_a > 0):
            raise ValueError("dac_full_scale_v, supply_v and current_limit_a must be > 0")

    def motor_volts(self, dac: int) -> float:
        """Motor terminal voltage for one DAC code."""
        v_dac = (dac - 0x80) / 128.0 * self.dac_full_scale_v
        return max(-self.supply_v, min(self.supply_v, self.gain_v_per_v * v_dac))


@dataclass(frozen=True, slots=True)
class CurrentSensorParams:
    """The motor-current measurement (fig 3.8 raw, fig 3.9 low-passed).

    Args:
        noise_a: white noise RMS on every sample (fig 3.8 was "too noisy for
            interpretation": comparable to the 100–300 mA signals).
        lowpass_tau_s: time constant of the optional first-order filter of fig 3.9; 0 = raw.
    """

    noise_a: float = 0.04
    lowpass_tau_s: float = 0.0


@dataclass(frozen=True, slots=True)
class JointRangeParams:
    """End stops, limit switches and encoders (§3.6, §3.7).

    The calibration (§3.6) drives the shoulder up, then raises the elbow, then turns the
    base clockwise (positive) to its end stop, so the switches sit at the upper ends:
    a switch is made while the joint is at or above `switch_deg`.  The mechanical end
    stops are `stop_beyond_deg` outside both software limits.

    Args:
        lower_deg: lower software limits (cell.robot).
        upper_deg: upper software limits (cell.robot).
        stop_beyond_deg: how far past each limit the hard stop is.
        switch_deg: limit-switch positions (default: the upper limits 150, 110, 180).
        counts_per_deg: encoder resolution (80 / 83 / 80, §3.7).
        random_zero: the counters start at a random value at power-up; the controller
            must calibrate.  False: count 0 at 0°.
    """

    lower_deg: Triple = LOWER_DEG
    upper_deg: Triple = UPPER_DEG
    stop_beyond_deg: float = 2.0
    switch_deg: Triple = UPPER_DEG
    counts_per_deg: tuple[int, int, int] = COUNTS_PER_DEG
    random_zero: bool = True


def _default_friction() -> tuple[FrictionParams, FrictionParams, FrictionParams]:
    """Base, shoulder, elbow: the elbow's static friction holds the forearm at park unpowered."""
    return (
        FrictionParams(static_nm=2.0, coulomb_nm=1.5, viscous_nm_s_per_rad=0.5),
        FrictionParams(static_nm=1.0, coulomb_nm=0.8, viscous_nm_s_per_rad=0.5),
        FrictionParams(static_nm=2.5, coulomb_nm=2.0, viscous_nm_s_per_rad=0.3),
    )


def _default_motors() -> tuple[MotorParams, MotorParams, MotorParams]:
    """Base and shoulder 300:1 (≈ 76 °/s no-load at 24 V), elbow 250:1 (≈ 92 °/s)."""
    return (MotorParams(), MotorParams(), MotorParams(gear_ratio=250.0))


@dataclass(frozen=True, slots=True)
class PlantParams:
    """The whole plant.  Frozen: build variants with `dataclasses.replace` or `from_mapping`.

    Args:
        masses: link and tail masses.
        spring: the shoulder balance spring.
        friction: per joint (base, shoulder, elbow).
        base_load: the base friction's dependence on the arm's balance.
        motors: per joint.
        amplifier: DAC and servo amplifier, shared.
        current: current measurement noise and filter.
        joints: end stops, switches, encoders.
        start_deg: the configuration at power-up (default: park).
        physics_dt_s: the integration step; `Plant.step` sub-steps by it.
        rest_speed_deg_s: below this a joint counts as stationary, and sticks if static
            friction can hold it (about one encoder count in 0.12 s: slower creep is caught).
    """

    masses: MassParams = field(default_factory=MassParams)
    spring: SpringParams = field(default_factory=SpringParams)
    friction: tuple[FrictionParams, FrictionParams, FrictionParams] = field(
        default_factory=_default_friction
    )
    base_load: BaseLoadParams = field(default_factory=BaseLoadParams)
    motors: tuple[MotorParams, MotorParams, MotorParams] = field(default_factory=_default_motors)
    amplifier: AmplifierParams = field(default_factory=AmplifierParams)
    current: CurrentSensorParams = field(default_factory=CurrentSensorParams)
    joints: JointRangeParams = field(default_factory=JointRangeParams)
    start_deg: Triple = PARK_DEG
    physics_dt_s: float = 1.0e-3
    rest_speed_deg_s: float = 0.1

    def __post_init__(self) -> None:
        if not 0 < self.physics_dt_s <= 5e-3:
            raise ValueError(f"physics_dt_s must be in (0, 0.005], got {self.physics_dt_s}")
        if len(self.friction) != 3 or len(self.motors) != 3 or len(self.start_deg) != 3:
            raise ValueError("friction, motors and start_deg need one entry per joint")
        lo = [a - self.joints.stop_beyond_deg for a in self.joints.lower_deg]
        hi = [a + self.joints.stop_beyond_deg for a in self.joints.upper_deg]
        for j, q in enumerate(self.start_deg):
            if not (math.isfinite(q) and lo[j] <= q <= hi[j]):
                raise ValueError(
                    f"start_deg[{j}] = {q} is outside the end stops [{lo[j]}, {hi[j]}]"
                )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> Self:
        """Defaults overridden by a nested mapping, e.g. a scenario's ``[plant]`` TOML table.

        Per-joint tables are lists of three tables (``friction = [{...}, {...}, {...}]``);
        a missing entry keeps its default.  Unknown keys raise ValueError naming the key.
        """
        return override(cls(), data, "plant")
