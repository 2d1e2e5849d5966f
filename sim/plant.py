"""The simulated RM-501: θ1..θ3 driven by 8-bit DACs through servo amplifiers and DC motors.

Model (sim/PLANT.md has the derivation and the figures it reproduces):

* Rigid body: the Lagrangian of §8.2 with the links as point masses at their centres
  (fig 8.1) plus the gripper at the fore-tip and the motor tail on the base, and the
  reflected rotor inertia N²·J on the diagonal.  Positions come from `cell.robot`; the
  Jacobians follow from them (rotation about the shoulder and the elbow axes), so the
  Coriolis, centripetal and gravity terms are exact for that mass model.
* Shoulder balance spring (§8.6a(i)), base friction that grows with the unbalanced
  load on the base gearbox (§8.6a(ii)), static + Coulomb + viscous friction (§8.4).
* Motors: V = R·i + L·di/dt + k·N·ω; the current is integrated exactly over a step
  (stable for any L/R) and clipped at the amplifier's limit, so the current follows
  torque and, when a joint is jammed, climbs to V/R as the back-EMF vanishes (§7.4).
* Semi-implicit Euler at `physics_dt_s` (1 ms).  Friction follows a Stribeck curve
  from static to Coulomb.  Static friction is a constraint: stationary joints stay
  stuck while the force needed to hold them is within their static friction; a moving
  joint whose velocity would cross zero stops exactly.  Jams, end stops and obstacle
  contacts are the same constraint with unlimited holding force in one or both
  directions, so there is no chatter.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cell.robot import elbow_and_foretip
from protocol.g64.registers import COUNTER_MODULUS
from sim.params import GRAVITY_M_S2, PlantParams

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Q = tuple[float, float, float]


def _triple(values: npt.ArrayLike) -> Q:
    """Three numbers as a tuple of Python floats (the public boundary's type)."""
    a, b, c = np.asarray(values, dtype=np.float64).tolist()
    return (a, b, c)


class ContactSensor(Protocol):
    """What the plant needs from collision truth (sim.truth.CollisionTruth implements it)."""

    def check(self, t_s: float, q_deg: Sequence[float]) -> Sequence[object]:
        """Check one configuration; return the contacts that began now."""
        ...

    @property
    def depth_mm(self) -> float:
        """Deepest current penetration, 0 when nothing touches."""
        ...


class Plant:
    """The RM-501's first three joints.  Not thread-safe: step it from one task.

    Args:
        params: every physical constant (sim.params).
        seed: seeds the current noise and the power-up encoder values (deterministic per seed).
        truth: optional collision truth checked after every physics step; contacts jam
            the joints that were driving into the obstacle (see `set_truth`).
    """

    def __init__(
        self,
        params: PlantParams | None = None,
        seed: int | None = 0,
        *,
        truth: ContactSensor | None = None,
    ) -> None:
        self.params = p = params if params is not None else PlantParams()
        self._rng = np.random.default_rng(seed)
        m = p.masses
        self._m_kg = (m.upper_arm_kg, m.forearm_kg, m.gripper_kg)
        self._tail_moment_kg_m = m.tail_kg * m.tail_behind_mm / 1000.0
        self._base_inertia = m.base_inertia_kg_m2 + m.tail_kg * (m.tail_behind_mm / 1000.0) ** 2
        self._gear = np.array([mo.gear_ratio for mo in p.motors])
        self._kt = np.array([mo.torque_constant_nm_per_a for mo in p.motors])
        self._r_ohm = np.array([mo.resistance_ohm for mo in p.motors])
        self._l_h = np.array([mo.inductance_h for mo in p.motors])
        with np.errstate(divide="ignore"):  # no inductance: R/L = inf, the current follows at once
            self._r_per_l = self._r_ohm / self._l_h
        self._reflected = tuple(float(mo.gear_ratio**2 * mo.rotor_inertia_kg_m2) for mo in p.motors)
        self._fs = np.array([f.static_nm for f in p.friction])
        self._fc = np.array([f.coulomb_nm for f in p.friction])
        self._visc = np.array([f.viscous_nm_s_per_rad for f in p.friction])
        self._stribeck_rad_s = np.radians([f.stribeck_deg_s for f in p.friction])
        jr = p.joints
        self._stop_lo = np.radians(np.asarray(jr.lower_deg) - jr.stop_beyond_deg)
        self._stop_hi = np.radians(np.asarray(jr.upper_deg) + jr.stop_beyond_deg)
        self._switch_deg = np.asarray(jr.switch_deg, dtype=np.float64)
        self._cpd = np.asarray(jr.counts_per_deg, dtype=np.float64)
        self._count_zero = (
            self._rng.integers(0, COUNTER_MODULUS, 3) if jr.random_zero else np.zeros(3, np.int64)
        )
        self._rest_rad_s = math.radians(p.rest_speed_deg_s)
        self._spring_cutoff_rad = math.radians(p.spring.cutoff_deg)

        self._q = np.radians(np.asarray(p.start_deg, dtype=np.float64))
        self._qd = np.zeros(3)
        self._i_a = np.zeros(3)
        self._i_meas_a = np.zeros(3)
        self._t_s = 0.0
        self._dacs: tuple[int, int, int] = (0x80, 0x80, 0x80)
        self._volts = np.zeros(3)
        self._jammed = np.zeros(3, dtype=np.bool_)
        self._block_pos = np.zeros(3, dtype=np.bool_)
        self._block_neg = np.zeros(3, dtype=np.bool_)
        self._truth = truth
        self._last_depth_mm = 0.0

    # ----------------------------------------------------------------- inputs
    def set_dacs(self, dacs: Sequence[int]) -> None:
        """Set the three DAC codes (offset binary, 0x80 = zero drive); ValueError on bad codes."""
        if len(dacs) != 3 or not all(
            isinstance(d, int | np.integer) and not isinstance(d, bool) and 0 <= d <= 0xFF
            for d in dacs
        ):
            raise ValueError(f"dacs must be three integers 0..255, got {dacs!r}")
        self._dacs = (int(dacs[0]), int(dacs[1]), int(dacs[2]))
        self._volts = np.array([self.params.amplifier.motor_volts(d) for d in self._dacs])

    def jam(self, joint: int, jammed: bool = True) -> None:
        """Jam (or free) one joint's gear train in both directions, as in the §7.4 tests."""
        if joint not in (0, 1, 2):
            raise ValueError(f"joint must be 0, 1 or 2, got {joint!r}")
        self._jammed[joint] = jammed
        log.info("joint %d %s at t=%.3f s", joint, "jammed" if jammed else "freed", self._t_s)

    def set_truth(self, truth: ContactSensor | None) -> None:
        """Attach collision truth: checked after every physics step, contacts jam the arm.

        A joint moving when a contact begins, or while it deepens, is blocked in its
        direction of motion (it can still back away); blocks clear when contact ends.
        """
        self._truth = truth
        self._block_pos[:] = False
        self._block_neg[:] = False
        self._last_depth_mm = 0.0

    # ----------------------------------------------------------------- outputs
    @property
    def t_s(self) -> float:
        """Simulated time since power-up."""
        return self._t_s

    @property
    def dacs(self) -> tuple[int, int, int]:
        """The DAC codes in force."""
        return self._dacs

    @property
    def q_deg(self) -> Q:
        """Joint angles in degrees."""
        return _triple(np.degrees(self._q))

    @property
    def qd_deg_s(self) -> Q:
        """Joint velocities in degrees per second."""
        return _triple(np.degrees(self._qd))

    @property
    def currents_a(self) -> Q:
        """Measured motor currents (noise of fig 3.8, optional low-pass of fig 3.9)."""
        return _triple(self._i_meas_a)

    @property
    def true_currents_a(self) -> Q:
        """Motor currents without measurement noise (for tests and ground truth)."""
        return _triple(self._i_a)

    @property
    def encoder_counts(self) -> tuple[int, int, int]:
        """Raw 16-bit counter values (arbitrary zero at power-up, wrapping)."""
        counts = np.floor(np.degrees(self._q) * self._cpd + 0.5).astype(np.int64) + self._count_zero
        c = np.mod(counts, COUNTER_MODULUS)
        return (int(c[0]), int(c[1]), int(c[2]))

    @property
    def limit_switches(self) -> tuple[bool, bool, bool]:
        """Whether each calibration switch is made (joint at or beyond its switch angle)."""
        made = np.degrees(self._q) >= self._switch_deg - 1e-9
        return (bool(made[0]), bool(made[1]), bool(made[2]))

    @property
    def jammed(self) -> tuple[bool, bool, bool]:
        """Joints held: jammed by `jam` or blocked by an obstacle contact."""
        held = self._jammed | self._block_pos | self._block_neg
        return (bool(held[0]), bool(held[1]), bool(held[2]))

    @property
    def tilt_moment_nm(self) -> float:
        """Moment of the arm and tail about the base bearing (0 = balanced, §8.6a(ii))."""
        return self._arm(self._q, self._qd)[3]

    @property
    def energy_j(self) -> float:
        """Kinetic + gravitational + spring + magnetic energy (never grows without drive)."""
        mass, _, _, _, potential = self._arm(self._q, self._qd)
        kinetic = 0.5 * float(self._qd @ mass @ self._qd)
        magnetic = 0.5 * float(self._l_h @ self._i_a**2)
        return kinetic + potential + self._spring_energy(float(self._q[1])) + magnetic

    def mass_points_mm(self) -> FloatArray:
        """Point masses (upper-arm centre, forearm centre, gripper) in mm. Shape (3, 3)."""
        elbow, foretip = elbow_and_foretip(np.degrees(self._q))
        return np.stack([elbow[0] / 2.0, (elbow[0] + foretip[0]) / 2.0, foretip[0]])

    # --------------------------------------------------------------- dynamics
    def _arm(
        self, q: FloatArray, qd: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, float, float]:
        """Mass matrix (3, 3), velocity terms (3,), gravity (3,), tilt moment, potential energy.

        Each point mass moves in the arm's vertical plane at radius r, height z; the base
        turns that plane.  ∂(r, z)/∂θ2 = (−z, r) (rotation about the shoulder) and
        ∂(r, z)/∂θ3 = (−(z − z_e), r − r_e) for points on the forearm.  The velocity
        terms are Σ m·Jᵀ·(J̇·q̇) in the plane plus the base's centripetal and Coriolis
        parts.  Scalar arithmetic: three points, and numpy's per-call cost would dominate.
        """
        elbow, foretip = elbow_and_foretip(np.degrees(q))
        ex, ey, ez = elbow[0].tolist()
        fx, fy, fz = foretip[0].tolist()
        q1, w1, w2, w3 = float(q[0]), float(qd[0]), float(qd[1]), float(qd[2])
        c1, s1 = math.cos(q1), math.sin(q1)
        r_e, z_e = (ex * c1 + ey * s1) / 1000.0, ez / 1000.0
        r_f, z_f = (fx * c1 + fy * s1) / 1000.0, fz / 1000.0
        r_e_d, z_e_d = -z_e * w2, r_e * w2  # the elbow's planar velocity
        m11 = self._base_inertia
        m22 = m23 = m33 = b1 = b2 = b3 = g2 = g3 = mr = mz = 0.0
        points = (
            (self._m_kg[0], r_e / 2.0, z_e / 2.0, 0.0),
            (self._m_kg[1], (r_e + r_f) / 2.0, (z_e + z_f) / 2.0, 1.0),
            (self._m_kg[2], r_f, z_f, 1.0),
        )
        for m, r, z, w in points:
            jr2, jr3, jz2, jz3 = -z, -w * (z - z_e), r, w * (r - r_e)
            rd, zd = jr2 * w2 + jr3 * w3, jz2 * w2 + jz3 * w3
            ra = -zd * w2 - w * (zd - z_e_d) * w3  # velocity-product accelerations
            za = rd * w2 + w * (rd - r_e_d) * w3
            m11 += m * r * r
            m22 += m * (jr2 * jr2 + jz2 * jz2)
            m23 += m * (jr2 * jr3 + jz2 * jz3)
            m33 += m * (jr3 * jr3 + jz3 * jz3)
            b1 += 2.0 * w1 * m * r * rd
            b2 += m * (jr2 * ra + jz2 * za - r * jr2 * w1 * w1)
            b3 += m * (jr3 * ra + jz3 * za - r * jr3 * w1 * w1)
            g2 += m * jz2
            g3 += m * jz3
            mr += m * r
            mz += m * z
        j1, j2, j3 = self._reflected
        mass = np.array([[m11 + j1, 0.0, 0.0], [0.0, m22 + j2, m23], [0.0, m23, m33 + j3]])
        bias = np.array([b1, b2, b3])
        gravity = np.array([0.0, GRAVITY_M_S2 * g2, GRAVITY_M_S2 * g3])
        tilt = GRAVITY_M_S2 * (mr - self._tail_moment_kg_m)
        return mass, bias, gravity, tilt, GRAVITY_M_S2 * mz

    def _spring_torque(self, q2_rad: float) -> float:
        """The balance spring's lifting torque, C·cos(90°·θ2/cutoff) below the cutoff (§8.6a)."""
        if q2_rad >= self._spring_cutoff_rad:
            return 0.0
        k = math.pi / 2.0 / self._spring_cutoff_rad
        return self.params.spring.peak_nm * max(0.0, math.cos(k * q2_rad))

    def _spring_energy(self, q2_rad: float) -> float:
        """Potential of `_spring_torque` (its negative integral), continuous at the cutoff."""
        k = math.pi / 2.0 / self._spring_cutoff_rad
        x = min(q2_rad, self._spring_cutoff_rad)
        return -self.params.spring.peak_nm * math.sin(k * x) / k

    # ------------------------------------------------------------ integration
    def step(self, dt_s: float) -> None:
        """Advance by `dt_s` in equal sub-steps no longer than `params.physics_dt_s`."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        if dt_s == 0.0:
            return
        n = max(1, math.ceil(dt_s / self.params.physics_dt_s - 1e-9))
        h = dt_s / n
        for _ in range(n):
            self._substep(h)

    def _substep(self, h: float) -> None:
        """One semi-implicit Euler step with stick-slip friction as a constraint."""
        q, qd = self._q, self._qd
        back_emf = self._kt * self._gear * qd
        i_ss = (self._volts - back_emf) / self._r_ohm
        decay = np.exp(-h * self._r_per_l)
        limit = self.params.amplifier.current_limit_a
        self._i_a = np.clip(i_ss + (self._i_a - i_ss) * decay, -limit, limit)
        mass, bias, gravity, tilt, _ = self._arm(q, qd)
        force = self._gear * self._kt * self._i_a - bias - gravity - self._visc * qd
        force[1] += self._spring_torque(float(q[1]))
        load = self.params.base_load.per_nm * abs(tilt)
        static = self._fs.copy()
        coulomb = self._fc.copy()
        static[0] += load
        coulomb[0] += load

        hard_pos = self._jammed | self._block_pos | (q >= self._stop_hi)
        hard_neg = self._jammed | self._block_neg | (q <= self._stop_lo)
        qd = qd.copy()
        qd[(hard_pos & (qd > 0)) | (hard_neg & (qd < 0))] = (
            0.0  # inelastic: a stop absorbs the impact
        )
        cap_pos = np.where(hard_pos, np.inf, static)
        cap_neg = np.where(hard_neg, np.inf, static)
        moving = np.abs(qd) > self._rest_rad_s
        stuck = ~moving
        kinetic = coulomb + (static - coulomb) * np.exp(-((qd / self._stribeck_rad_s) ** 2))
        friction = -kinetic * np.sign(qd) * moving
        acc = np.zeros(3)
        while True:
            free = ~stuck
            acc[:] = 0.0
            if free.all():
                acc[:] = np.linalg.solve(mass, force + friction)
            elif free.any():
                acc[free] = np.linalg.solve(mass[np.ix_(free, free)], (force + friction)[free])
            push = force - mass @ acc  # force each stuck joint's constraint must resist
            up = stuck & (push > cap_pos)
            down = stuck & (push < -cap_neg)
            if not (up.any() or down.any()):
                break
            stuck &= ~(up | down)
            friction[up] = -static[up]  # breakaway: the Stribeck curve starts at static friction
            friction[down] = static[down]

        qd_new = np.where(stuck, 0.0, qd + acc * h)
        qd_new[moving & (np.sign(qd_new) != np.sign(qd))] = 0.0  # friction stops it exactly
        q_new = q + qd_new * h
        over = (q_new > self._stop_hi) | (q_new < self._stop_lo)
        q_new = np.clip(q_new, self._stop_lo, self._stop_hi)
        qd_new[over] = 0.0
        self._q, self._qd = q_new, qd_new
        self._t_s += h
        self._measure_currents(h)
        self._check_contacts()

    def _measure_currents(self, h: float) -> None:
        """Sample the current sensor: noise of fig 3.8, then the optional low-pass of fig 3.9."""
        sensor = self.params.current
        raw = self._i_a + sensor.noise_a * self._rng.standard_normal(3)
        if sensor.lowpass_tau_s > 0.0:
            alpha = 1.0 - math.exp(-h / sensor.lowpass_tau_s)
            self._i_meas_a = self._i_meas_a + alpha * (raw - self._i_meas_a)
        else:
            self._i_meas_a = raw

    def _check_contacts(self) -> None:
        """Ask collision truth about this step; jam joints that drive deeper into contact."""
        truth = self._truth
        if truth is None:
            return
        onsets = truth.check(self._t_s, self.q_deg)
        depth = truth.depth_mm
        if depth <= 0.0:
            if (self._block_pos | self._block_neg).any():
                log.info("contact ended at t=%.3f s: joints free", self._t_s)
            self._block_pos[:] = False
            self._block_neg[:] = False
        elif onsets or depth > self._last_depth_mm + 1e-9:
            self._block_pos |= self._qd > 0
            self._block_neg |= self._qd < 0
            self._qd = np.where(self._block_pos | self._block_neg, 0.0, self._qd)
        self._last_depth_mm = depth


# ------------------------------------------------------ §8.4 identification experiments
def _experiment_plant(params: PlantParams, q_deg: Sequence[float], joint: int) -> Plant:
    """A quiet plant at `q_deg` (no current noise, encoder zero at 0°), other joints jammed."""
    quiet = dataclasses.replace(
        params,
        start_deg=_triple(q_deg),
        current=dataclasses.replace(params.current, noise_a=0.0),
        joints=dataclasses.replace(params.joints, random_zero=False),
    )
    plant = Plant(quiet, seed=None)
    for other in {0, 1, 2} - {joint}:
        plant.jam(other)
    return plant


def _moves(
    params: PlantParams,
    q_deg: Sequence[float],
    joint: int,
    code: int,
    direction: int,
    trial_s: float,
) -> bool:
    """Whether one DAC code, held for `trial_s`, moves `joint` in `direction`.

    Motion is read from the joint angle (an ideal encoder): in this model a joint held by
    static friction does not move at all, so any displacement is breakaway.
    """
    plant = _experiment_plant(params, q_deg, joint)
    start = plant.q_deg[joint]
    dacs = [0x80, 0x80, 0x80]
    dacs[joint] = code
    plant.set_dacs(dacs)
    plant.step(trial_s)
    return (plant.q_deg[joint] - start) * direction > 0.0


def breakaway_currents_a(
    params: PlantParams, q_deg: Sequence[float], joint: int, trial_s: float = 0.02
) -> tuple[float, float]:
    """The §8.4i static test: the motor currents at which `joint` starts to move up and down.

    As in the dissertation, the other joints are held, and the DAC output is raised one
    bit at a time until the joint moves (here by bisection over the 256 codes,
    which gives the same code because motion is monotone in the drive).  The current is
    the stall current at that code.  Gravity is then ``(i_up + i_down) / 2`` and the
    static friction ``(i_up − i_down) / 2``.

    Returns:
        (i_up, i_down) in A; ``nan`` where even full drive does not move the joint.
    """
    found: list[float] = []
    for direction in (1, -1):
        lo, hi = (0, 0xFF) if direction > 0 else (0xFF, 0)
        if not _moves(params, q_deg, joint, hi, direction, trial_s):
            found.append(math.nan)
            continue
        if _moves(params, q_deg, joint, lo, direction, trial_s):
            hi = lo
        while abs(hi - lo) > 1:  # invariant: `hi` moves the joint, `lo` does not
            mid = (lo + hi) // 2
            if _moves(params, q_deg, joint, mid, direction, trial_s):
                hi = mid
            else:
                lo = mid
        volts = params.amplifier.motor_volts(hi)
        found.append(volts / params.motors[joint].resistance_ohm)
    return found[0], found[1]


def steady_velocity(
    params: PlantParams,
    q_deg: Sequence[float],
    joint: int,
    code: int,
    run_s: float = 1.5,
    window_s: float = 0.5,
) -> tuple[float, float]:
    """The §8.4ii single-joint motion test: constant drive, the other joints held.

    Returns:
        (velocity in °/s from the encoder over the last `window_s`, mean current in A).
    """
    plant = _experiment_plant(params, q_deg, joint)
    dacs = [0x80, 0x80, 0x80]
    dacs[joint] = code
    plant.set_dacs(dacs)
    plant.step(run_s - window_s)
    start = plant.encoder_counts[joint]
    dt_s = params.physics_dt_s
    n = max(1, round(window_s / dt_s))
    current = 0.0
    for _ in range(n):
        plant.step(dt_s)
        current += plant.true_currents_a[joint]
    counts = (
        plant.encoder_counts[joint] - start + COUNTER_MODULUS // 2
    ) % COUNTER_MODULUS - COUNTER_MODULUS // 2
    cpd = params.joints.counts_per_deg[joint]
    return counts / cpd / (n * dt_s), current / n
