"""One destination of the arm (`Move`); degrees ↔ counts is `cell.robot`'s."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from cell.robot import counts_to_deg
from protocol.messages import MoveFlags, Q

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class Purpose(StrEnum):
    """Why a move is made."""

    PARK = "park"
    PATH = "path"
    RETRACE = "retrace"
    IDLE = "idle"
    BACK_OFF = "back-off"
    """Back along the trail after a collision stop (§9.6)."""
    HOLD = "hold"
    """Servo on a fixed point; never completes."""


@dataclass(frozen=True, slots=True)
class Move:
    """One destination for the three joints.

    Args:
        target_counts: calibrated counts. Shape (3,).
        flags: the §7.3 flag byte.
        speed: cap on the drive (fraction of full).
        number: move number within its locus (or a running count for the idle task).
        path_id: the locus (0 for park, retrace and idle moves).
        final: the goal: reached within the goal tolerance, settled.
        purpose: why.
    """

    target_counts: IntArray
    flags: MoveFlags
    speed: float
    number: int
    path_id: int
    final: bool
    purpose: Purpose

    @property
    def target_deg(self) -> Q:
        """The destination in degrees."""
        return to_q(counts_to_deg(self.target_counts))


def hold_at(counts: IntArray, path_id: int = 0) -> Move:
    """The move that holds the arm at `counts` (the optimum tables, full drive available)."""
    return Move(counts.copy(), MoveFlags.VITAL, 1.0, 0, path_id, True, Purpose.HOLD)


def to_q(values: FloatArray) -> Q:
    """A (3,) array → a configuration tuple."""
    return (float(values[0]), float(values[1]), float(values[2]))
