"""Phase-plane look-up tables of the joint servo (§3.7, fig 3.17) and the strategic tables (§7.3).

A table maps (position error e, change of error per period δe) to a drive in [-1, 1]
(±1 = full drive, 0 = the DAC's zero 0x80).  For a target ahead (e > 0):

* far from the target, full drive towards it, until the *switching region*: the
  speed of approach s = −δe reaches the switching curve v(e) = √(2a(|e| − K)), the
  speed from which the joint just stops at the edge of the proportional band;
* through the switching region, reverse drive: the curve's own drive (the plant is
  close to a velocity source, drive ≈ speed / full speed) less (s − v(e)) /
  `speed_band`, so a joint well above the curve gets full reverse and one on it
  follows it down.  The 1990 table switched to full reverse outright; at 100 Hz
  against the sim's plant, which brakes seven times harder under full reverse than
  a gentle curve assumes, that chatters between ±full drive (±3 A) all the way down,
  so the reverse is proportional here;
* inside |e| ≤ K, proportional control only: kp·e + kd·δe, with a minimum drive
  that overcomes static friction outside the goal dead band.

The tables are sampled once from these parameters on a log-spaced grid (fine near
zero, coarse far out) and read by bilinear interpolation, so that a cycle costs a
few numpy gathers for all three joints.

Strategic variants (§7.3), built from the same law:

* **optimum**: the law above;
* **irrelevant stop** (the joint restarts in the same direction): the switching
  curve aims at a creep speed instead of zero, v² = s_c² + 2a(|e| − K), and a preset
  output `creep` is kept at zero error, so the joint slows but never stops; past the
  point the creep ramps down to nothing over `overshoot_counts` (it holds there, without
  the optimum table's hard pull back, until the move ends);
* **irregular stop** (the joint restarts in the opposite direction): the law scaled
  by a low `gain` (drive and assumed deceleration), so the joint moves slowly and
  never quite reaches the non-vital destination.

The irrelevant table is not odd-symmetric, so every table is indexed in the move's
own direction: `lookup(e·dir, δe·dir)·dir`, with dir = sign(target − start).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class TableKind(StrEnum):
    """The strategic level's three families of table (§7.3)."""

    OPTIMUM = "optimum"
    IRRELEVANT = "irrelevant"
    IRREGULAR = "irregular"


@dataclass(frozen=True, slots=True)
class LawParams:
    """The phase-plane law of one joint, in encoder counts and servo periods.

    Args:
        decel_cpp2: deceleration assumed under full reverse, counts per period².
        prop_band_counts: K, the half-width of the proportional region.
        kp: drive per count of error inside the proportional region.
        kd: drive per count-per-period of δe inside the proportional region.
        full_speed_cpp: the joint's speed at full drive, counts per period.
        speed_band: speed excess over the curve, as a fraction of full speed, that
            gives full reverse.
        min_drive: smallest drive inside the proportional region (static friction).
        dead_band_counts: no drive within this error (half the goal tolerance).
        drive_max: largest drive (1 = full; <1 for a slow move or a low-gain table).
        creep: preset drive at zero error in the move's direction (irrelevant stop).
        creep_speed_cpp: the speed of approach the switching curve aims at, counts per period.
        overshoot_counts: beyond this overshoot the irrelevant table pulls back.
    """

    decel_cpp2: float
    prop_band_counts: float
    kp: float
    kd: float
    full_speed_cpp: float
    speed_band: float = 0.25
    min_drive: float = 0.0
    dead_band_counts: float = 2.0
    drive_max: float = 1.0
    creep: float = 0.0
    creep_speed_cpp: float = 0.0
    overshoot_counts: float = 80.0

    def __post_init__(self) -> None:
        for name in ("decel_cpp2", "prop_band_counts", "full_speed_cpp", "speed_band"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.drive_max <= 1:
            raise ValueError(f"drive_max must be in (0, 1], got {self.drive_max}")
        if not 0 <= self.creep < 1 or not 0 <= self.min_drive < 1:
            raise ValueError("creep and min_drive must be in [0, 1)")
        if self.kp < 0 or self.kd < 0 or self.dead_band_counts < 0 or self.creep_speed_cpp < 0:
            raise ValueError("kp, kd, dead_band_counts and creep_speed_cpp must be >= 0")


def law(params: LawParams, e: FloatArray, de: FloatArray) -> FloatArray:
    """The drive for errors `e` and changes of error `de` (same shape); the target lies at +e."""
    sign = np.where(e >= 0.0, 1.0, -1.0)
    ae = np.abs(e)
    approach = -de * sign  # speed towards the target, counts per period
    to_go = np.maximum(ae - params.prop_band_counts, 0.0)
    curve = np.sqrt(params.creep_speed_cpp**2 + 2.0 * params.decel_cpp2 * to_go)
    v_full = params.full_speed_cpp
    far = np.clip(curve / v_full - (approach - curve) / (params.speed_band * v_full), -1.0, 1.0)
    far = far * sign
    near = params.kp * e + params.kd * de
    near = np.where(
        ae > params.dead_band_counts,
        np.sign(near) * np.maximum(np.abs(near), params.min_drive),
        near,
    )
    drive = np.where(ae > params.prop_band_counts, far, near)
    if params.creep > 0.0:
        # Irrelevant stop: never below the creep forward; past the point, ramp it out.
        ramp = params.creep * np.clip(1.0 + e / params.overshoot_counts, 0.0, 1.0)
        past = np.where(e >= -params.overshoot_counts, ramp, np.clip(drive, -params.creep, 0.0))
        drive = np.where(e >= 0.0, np.maximum(drive, params.creep), past)
    out: FloatArray = np.clip(drive, -1.0, 1.0) * params.drive_max
    return out


def _log_axis(limit: float, scale: float, half_bins: int) -> FloatArray:
    """A symmetric axis, uniform in sign(x)·log1p(|x|/scale), spanning ±limit."""
    u = np.linspace(-np.log1p(limit / scale), np.log1p(limit / scale), 2 * half_bins + 1)
    axis: FloatArray = np.sign(u) * np.expm1(np.abs(u)) * scale
    return axis


@dataclass(frozen=True, slots=True)
class PhasePlaneTable:
    """One sampled table: `values[i, j]` = drive at (`e_axis[i]`, `de_axis[j]`).

    Args:
        kind: the strategic family it belongs to.
        params: the law it was sampled from.
        e_axis: error samples, counts, ascending. Shape (ne,).
        de_axis: change-of-error samples, counts per period, ascending. Shape (nd,).
        values: drives in [-1, 1]. Shape (ne, nd).
    """

    kind: TableKind
    params: LawParams
    e_axis: FloatArray
    de_axis: FloatArray
    values: FloatArray


def build_table(
    kind: TableKind,
    params: LawParams,
    e_limit_counts: float = 30000.0,
    de_limit_cpp: float = 600.0,
    half_bins: int = 192,
) -> PhasePlaneTable:
    """Sample the law of `params` on a log-spaced (e, δe) grid; errors beyond the limits clip."""
    e_axis = _log_axis(e_limit_counts, 0.5, half_bins)
    de_axis = _log_axis(de_limit_cpp, 0.25, half_bins)
    e, de = np.meshgrid(e_axis, de_axis, indexing="ij")
    return PhasePlaneTable(kind, params, e_axis, de_axis, law(params, e, de))


def variant(
    optimum: LawParams, kind: TableKind, gain: float = 1.0, creep: float = 0.0
) -> LawParams:
    """The parameters of a strategic variant of the optimum law.

    Args:
        optimum: the joint's optimum law.
        kind: which family.
        gain: irregular stop: scale of drive and deceleration (0 < gain ≤ 1).
        creep: irrelevant stop: preset drive at zero error (0 ≤ creep < 1).
    """
    if kind is TableKind.OPTIMUM:
        return optimum
    if kind is TableKind.IRREGULAR:
        if not 0 < gain <= 1:
            raise ValueError(f"irregular-stop gain must be in (0, 1], got {gain}")
        return replace(
            optimum,
            drive_max=optimum.drive_max * gain,
            decel_cpp2=optimum.decel_cpp2 * gain,
        )
    if not 0 < creep < 1:
        raise ValueError(f"irrelevant-stop creep must be in (0, 1), got {creep}")
    return replace(optimum, creep=creep)


class TableStack:
    """The tables in force for the three joints, read together in one vectorised lookup.

    All tables of one controller share their axes (built with the same limits), so
    the stack is a (3, ne, nd) array and a lookup is four gathers.
    """

    def __init__(self, tables: tuple[PhasePlaneTable, PhasePlaneTable, PhasePlaneTable]) -> None:
        for t in tables[1:]:
            if t.e_axis.shape != tables[0].e_axis.shape or not np.array_equal(
                t.e_axis, tables[0].e_axis
            ):
                raise ValueError("all tables in a stack must share their axes")
        self.tables = tables
        self._e_axis = tables[0].e_axis
        self._de_axis = tables[0].de_axis
        self._values = np.stack([t.values for t in tables])
        self._rows = np.arange(3)

    def lookup(self, e: FloatArray, de: FloatArray) -> FloatArray:
        """Bilinear drive for each joint; `e`, `de` shape (3,), counts and counts per period."""
        fi = _fractional_index(self._e_axis, e)
        fj = _fractional_index(self._de_axis, de)
        i0 = np.minimum(fi.astype(np.int64), self._e_axis.size - 2)
        j0 = np.minimum(fj.astype(np.int64), self._de_axis.size - 2)
        ti, tj = fi - i0, fj - j0
        v = self._values
        r = self._rows
        out: FloatArray = (
            v[r, i0, j0] * (1 - ti) * (1 - tj)
            + v[r, i0 + 1, j0] * ti * (1 - tj)
            + v[r, i0, j0 + 1] * (1 - ti) * tj
            + v[r, i0 + 1, j0 + 1] * ti * tj
        )
        return out


def _fractional_index(axis: FloatArray, x: FloatArray) -> FloatArray:
    """Fractional position of each x in an ascending axis, clipped to its ends."""
    idx: FloatArray = np.interp(x, axis, np.arange(axis.size, dtype=np.float64))
    return idx


@dataclass(frozen=True, slots=True)
class Selection:
    """The tables chosen for one move.

    Args:
        kinds: per joint, the family in force.
        stack: the tables themselves.
        latch_at_start: per joint, arrival is signalled at once (irregular stop, §7.3:
            "arrival at a joint destination was signalled immediately").
    """

    kinds: tuple[TableKind, TableKind, TableKind]
    stack: TableStack
    latch_at_start: npt.NDArray[np.bool_]


class StrategicLevel:
    """Chooses each joint's table per move (§7.3) from the locus flags and LUT-CHANGE messages.

    A move's flag byte with CHANGE_LUT set applies to all three joints; a LUT-CHANGE
    for (move, joint) overrides it for that joint.  VITAL (or no CHANGE_LUT) means the
    optimum table; otherwise IRRELEVANT picks the irrelevant-stop table and its absence
    the irregular-stop (low-gain) table.  The goal is always vital.

    Args:
        laws: the optimum law of each joint.
        full_speed_cpp: per joint, speed at full drive in counts per period (for the creep speed).
        default_creep: creep when a change does not give one.
        default_gain: low gain when a change does not give one.
        pass_creep: the creep through the planner's pass-through points.
    """

    _CACHE_MAX = 64

    def __init__(
        self,
        laws: tuple[LawParams, LawParams, LawParams],
        full_speed_cpp: tuple[float, float, float],
        default_creep: float,
        default_gain: float,
        pass_creep: float,
    ) -> None:
        self._laws = laws
        self._full_speed_cpp = full_speed_cpp
        self._default_creep = default_creep
        self._default_gain = default_gain
        self._pass_creep = pass_creep
        self._changes: dict[tuple[int, int], tuple[int, float, float]] = {}
        self._cache: dict[tuple[int, TableKind, float, float], PhasePlaneTable] = {}
        self.optimum = self._stack([(TableKind.OPTIMUM, 1.0, 0.0)] * 3)
        for joint in range(3):  # the default variants, so that no move waits for a table build
            self._table(joint, TableKind.IRRELEVANT, 1.0, default_creep)
            self._table(joint, TableKind.IRREGULAR, default_gain, 0.0)
            self._table(joint, TableKind.IRRELEVANT, 1.0, pass_creep)

    @property
    def changes(self) -> dict[tuple[int, int], tuple[int, float, float]]:
        """The LUT changes in force: (move, joint) → (flags, gain, creep)."""
        return dict(self._changes)

    def note_change(self, move: int, joint: int, flags: int, gain: float, creep: float) -> None:
        """Record a LUT-CHANGE; flags without CHANGE_LUT revert that joint to the optimum table."""
        if not 0 <= joint <= 2 or move < 0:
            raise ValueError(f"lut-change for joint {joint}, move {move} is out of range")
        if not 0 < gain <= 1 or not 0 <= creep < 1:
            raise ValueError(f"lut-change gain {gain} / creep {creep} out of range")
        if flags & 0x80:
            self._changes[(move, joint)] = (flags, gain, creep)
            self._table(joint, *self._resolve(flags, gain, creep))  # build now, not mid-move
        else:
            self._changes.pop((move, joint), None)

    def clear_changes(self) -> None:
        """Forget every LUT change (a locus of another task)."""
        self._changes.clear()

    def select(
        self,
        move: int,
        flags: int,
        final: bool,
        continues: npt.NDArray[np.bool_] | None = None,
    ) -> Selection:
        """The tables for move `move` whose locus flag byte is `flags`.

        Args:
            move: the move number within its locus.
            flags: the move's flag byte.
            final: the goal (always optimum).
            continues: per joint, whether the joint's next move goes on in the same
                direction.  A non-vital move flagged IRRELEVANT without CHANGE_LUT is a
                pass-through point (the planner's intermediate configurations): those
                joints get the irrelevant-stop table with the pass-through creep, the
                others stop there as usual.
        """
        chosen: list[tuple[TableKind, float, float]] = []
        passing = not flags & 0x81 and bool(flags & 0x02) and not final
        for joint in range(3):
            change = self._changes.get((move, joint))
            if final:
                chosen.append((TableKind.OPTIMUM, 1.0, 0.0))
            elif change is not None:
                chosen.append(self._resolve(*change))
            elif passing and continues is not None and continues[joint]:
                chosen.append((TableKind.IRRELEVANT, 1.0, self._pass_creep))
            else:
                chosen.append(self._resolve(flags, 1.0, 0.0))
        kinds = (chosen[0][0], chosen[1][0], chosen[2][0])
        latch = np.array([k is TableKind.IRREGULAR for k in kinds])
        return Selection(kinds, self._stack(chosen), latch)

    def _stack(self, chosen: list[tuple[TableKind, float, float]]) -> TableStack:
        return TableStack(
            (self._table(0, *chosen[0]), self._table(1, *chosen[1]), self._table(2, *chosen[2]))
        )

    def _resolve(self, flags: int, gain: float, creep: float) -> tuple[TableKind, float, float]:
        if not flags & 0x80 or flags & 0x01:
            return (TableKind.OPTIMUM, 1.0, 0.0)
        if flags & 0x02:
            return (TableKind.IRRELEVANT, 1.0, creep if creep > 0 else self._default_creep)
        return (TableKind.IRREGULAR, gain if gain < 1 else self._default_gain, 0.0)

    def _table(self, joint: int, kind: TableKind, gain: float, creep: float) -> PhasePlaneTable:
        key = (joint, kind, gain, creep)
        table = self._cache.get(key)
        if table is None:
            if len(self._cache) >= self._CACHE_MAX:
                self._cache = {k: v for k, v in self._cache.items() if k[1] is TableKind.OPTIMUM}
            params = variant(self._laws[joint], kind, gain=gain, creep=creep)
            if kind is TableKind.IRRELEVANT:
                params = replace(params, creep_speed_cpp=creep * self._full_speed_cpp[joint])
            table = build_table(kind, params)
            self._cache[key] = table
        return table
