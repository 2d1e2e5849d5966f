"""The Path Adapter (§7, §8): improves a planned path "only if time is available" (§1.2).

Two kinds of improvement:

* §8.6 rules from the simplified dynamics, as in the §8.7 code: for a segment with base
  motion, a via point half-way along the base move with the shoulder moved towards 0° by
  |Δθ1|/2 and the elbow moved from the lower of its two angles towards 180° by |Δθ1|/4
  (rule i, balance the base); for a segment with shoulder but no base motion, a via point
  half-way along the shoulder move with the elbow moved towards 90° by |Δθ2|/6 (rule ii,
  fold the forearm).  Rule (i) has precedence.  The signs in the OCR'd listing are garbled;
  these readings reproduce both examples of figure 8.29 exactly.  A via point is kept only
  if both new segments are CLEAR on the grid and the motion time (services.planner.timing)
  falls — an adaption never makes the path invalid or slower.
* §7.3 motor-current adaption over repeated tasks: at each non-vital via point the transient
  markers of the moves before and after say whether a joint restarted in the same direction
  (an irrelevant stop: keep a creep speed instead of stopping) or reversed (an irregular
  stop: a low-gain table, never reaching the point).  The adapter answers with LUT-CHANGE
  messages carrying the move flag byte, and each repetition strengthens the change
  (more creep, less gain), as §7.3 describes.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cell.grid import JointGrid, segments_clear
from cell.robot import LOWER_DEG, UPPER_DEG
from protocol.messages import LutChange, MoveFlags
from services.planner.timing import TimingConfig, motion_time_s

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

MOVE_TOL_DEG = 1e-6


def rule_via(a_deg: npt.ArrayLike, b_deg: npt.ArrayLike) -> tuple[str, FloatArray] | None:
    """The §8.6 via point for the segment a → b, with the rule that made it (None: no rule)."""
    a = np.asarray(a_deg, dtype=np.float64)
    b = np.asarray(b_deg, dtype=np.float64)
    d = b - a
    elbow_low = min(a[2], b[2])
    if abs(d[0]) > MOVE_TOL_DEG:  # rule (i): balance the base
        shoulder = b[1] - np.sign(b[1]) * abs(d[0]) / 2
        via = np.array([a[0] + d[0] / 2, shoulder, elbow_low + abs(d[0]) / 4])
        rule = "i"
    elif abs(d[1]) > MOVE_TOL_DEG:  # rule (ii): fold the forearm during shoulder moves
        via = np.array([a[0], a[1] + d[1] / 2, elbow_low - abs(d[1]) / 6])
        rule = "ii"
    else:
        return None
    # The §8.7 listing clips the elbow at 180° and the shoulder at −30°; we clip to every limit.
    return rule, np.clip(via, LOWER_DEG, UPPER_DEG)


@dataclass(frozen=True)
class Adaption:
    """The result of applying the §8.6 rules.

    Args:
        path_deg: the adapted path (n, 3).
        stops: indices of the points where the arm stops (vital points).
        time_before_s: motion time of the input path.
        time_after_s: motion time of the adapted path.
        applied: (segment index in the input, rule) for each via point added.
    """

    path_deg: FloatArray
    stops: tuple[int, ...]
    time_before_s: float
    time_after_s: float
    applied: tuple[tuple[int, str], ...] = ()

    @property
    def saving_s(self) -> float:
        """Seconds saved."""
        return self.time_before_s - self.time_after_s


def apply_rules(
    path_deg: npt.ArrayLike,
    blocked: npt.NDArray[np.bool_],
    grid: JointGrid,
    timing: TimingConfig,
    stops: Sequence[int] | None = None,
    min_saving_s: float = 0.02,
) -> Adaption:
    """Add §8.6 via points where they are CLEAR and make the motion faster.

    Args:
        path_deg: the planned path (n, 3).
        blocked: BLOCKED units the new segments are checked against.
        grid: the joint grid.
        timing: the time model the improvement is measured with.
        stops: vital points where the arm stops (default: START and GOAL only).
        min_saving_s: a via point must save at least this much (no clutter for nothing).
    """
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    stop_set = {0, len(p) - 1, *(stops or ())}
    before = motion_time_s(p, timing, sorted(stop_set))
    out: list[FloatArray] = [p[0]]
    out_stops = [0]
    applied: list[tuple[int, str]] = []
    for i in range(len(p) - 1):
        a, b = p[i], p[i + 1]
        made = rule_via(a, b)
        if made is not None:
            rule, via = made
            trial = np.vstack([a, via, b])
            clear = segments_clear(blocked, grid, trial[:-1], trial[1:]).all()
            gain = motion_time_s(trial[[0, 2]], timing, [0, 1]) - motion_time_s(
                trial, timing, [0, 2]
            )
            if clear and gain >= min_saving_s:
                out.append(via)
                applied.append((i, rule))
            else:
                log.debug("rule %s via %s on segment %d rejected (clear=%s)", rule, via, i, clear)
        out.append(b)
        if i + 1 in stop_set:
            out_stops.append(len(out) - 1)
    path = np.vstack(out)
    after = motion_time_s(path, timing, out_stops)
    if (
        after > before - min_saving_s
    ):  # the per-segment gains did not add up (ramps shared across a run)
        return Adaption(p, tuple(sorted(stop_set)), before, before, ())
    return Adaption(path, tuple(out_stops), before, after, tuple(applied))


def joints_moving(
    path_deg: npt.ArrayLike, task_points: Sequence[int], tol_deg: float = 0.5
) -> tuple[tuple[bool, bool, bool], ...]:
    """Per task move (from one task point of `path_deg` to the next), which joints move
    anywhere along it by more than `tol_deg`."""
    p = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    out = []
    for a, b in itertools.pairwise(task_points):
        span = p[a : b + 1]
        swing = span.max(axis=0) - span.min(axis=0)
        out.append((bool(swing[0] > tol_deg), bool(swing[1] > tol_deg), bool(swing[2] > tol_deg)))
    return tuple(out)


@dataclass
class _MoveState:
    """What the current adaption has learned about one (move, joint)."""

    kind: str = ""
    level: int = 0


@dataclass(frozen=True, slots=True)
class CurrentAdaptionConfig:
    """How strongly each repetition changes the look-up tables (§7.3).

    Args:
        creep_step: preset output at zero error added per repetition (irrelevant stops).
        gain_factor: table gain multiplied per repetition (irregular stops).
        max_creep: creep never exceeds this.
        min_gain: gain never falls below this.
    """

    creep_step: float = 0.05
    gain_factor: float = 0.7
    max_creep: float = 0.25
    min_gain: float = 0.3


@dataclass
class CurrentAdapter:
    """§7.3: learns LUT changes from transient markers over repeated runs of one locus.

    Feed it the transient markers of each move (from the Peak Detector, keyed by the move
    of the NEW-DEMAND they followed); at the end of a repetition `changes` gives the
    LUT-CHANGE messages for the next one.  Vital moves are never changed, and neither is a
    joint that does not move in one of the two moves around a via point (`moving`): its
    transients there are the other joints' load on it, not a stop of its own.

    Args:
        vital: per task move, whether its via point must be reached.
        cfg: how strongly each repetition changes the tables.
        moving: per task move, which joints move in it (`joints_moving`; empty or of another
            length than `vital`: all, as if unknown).
    """

    vital: tuple[bool, ...]
    cfg: CurrentAdaptionConfig = field(default_factory=CurrentAdaptionConfig)
    moving: tuple[tuple[bool, bool, bool], ...] = ()
    _markers: dict[tuple[int, int], int] = field(default_factory=dict)
    _state: dict[tuple[int, int], _MoveState] = field(default_factory=dict)

    def restored(self) -> CurrentAdapter:
        """The same task with everything learned forgotten (the LUT selection restored)."""
        return CurrentAdapter(self.vital, self.cfg, self.moving)

    def marker(self, move: int, joint: int, sign: int) -> None:
        """Record the transient marker Tm of a move's start for one joint (first one wins)."""
        if sign in (-1, 1):
            self._markers.setdefault((move, joint), sign)

    def flags(self, move: int) -> MoveFlags:
        """The flag byte of a move for the next repetition."""
        if self.vital[move]:
            return MoveFlags.VITAL
        kinds = {s.kind for (m, _), s in self._state.items() if m == move and s.kind}
        if not kinds:
            return MoveFlags.NONE
        flag = MoveFlags.CHANGE_LUT
        if kinds == {"irrelevant"}:
            flag |= MoveFlags.IRRELEVANT
        return flag

    def end_repetition(self) -> list[LutChange]:
        """Classify the stops of the repetition just run and return the LUT changes for the next.

        A via point ends move m−1 and starts move m.  With both markers of a joint known:
        equal signs — the drive kept its direction through the stop — is an irrelevant stop;
        opposite signs is an irregular (direction-changing) stop.
        """
        changes: list[LutChange] = []
        moves = sorted({m for m, _ in self._markers})
        for m in moves:
            if m == 0 or m >= len(self.vital) or self.vital[m - 1]:
                continue  # the via point that starts move m is move m−1's destination
            for j in range(3):
                if len(self.moving) == len(self.vital) and not (
                    self.moving[m - 1][j] and self.moving[m][j]
                ):
                    continue  # the joint stands still in one of the two moves
                before, after = self._markers.get((m - 1, j)), self._markers.get((m, j))
                if before is None or after is None:
                    continue
                kind = "irrelevant" if before == after else "irregular"
                st = self._state.setdefault((m - 1, j), _MoveState())
                st.level = st.level + 1 if st.kind == kind else 1
                st.kind = kind
                changes.append(self._change(m - 1, j, st))
        self._markers.clear()
        return changes

    def _change(self, move: int, joint: int, st: _MoveState) -> LutChange:
        if st.kind == "irrelevant":
            creep = min(self.cfg.max_creep, self.cfg.creep_step * st.level)
            return LutChange(move, MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT, joint, 1.0, creep)
        gain = max(self.cfg.min_gain, self.cfg.gain_factor**st.level)
        return LutChange(move, MoveFlags.CHANGE_LUT, joint, gain, 0.0)
