"""One destination of the arm (`Move`); degrees ↔ counts is `cell.robot`'s."""

from __future__ import annotations

from dataclasses import KW_ONLY, dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from cell.robot import counts_to_deg
from protocol.messages import MoveFlags, Q, as_q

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
    """One destination for the three joints (everything but the target by keyword).

    Args:
        target_counts: calibrated counts. Shape (3,).
        purpose: why.
        number: move number within its locus (or a running count for the idle task).
        flags: the §7.3 flag byte (the controller's own moves: vital).
        speed: cap on the drive (fraction of full).
        path_id: the locus (0 for park, retrace and idle moves).
        final: the goal: reached within the goal tolerance, settled.
    """

    target_counts: IntArray
    _: KW_ONLY
    purpose: Purpose
    number: int = 0
    flags: MoveFlags = MoveFlags.VITAL
    speed: float = 1.0
    path_id: int = 0
    final: bool = False

    @property
    def target_deg(self) -> Q:
        """The destination in degrees."""
        return as_q(counts_to_deg(self.target_counts))


def hold_at(counts: IntArray, path_id: int = 0) -> Move:
    """The move that holds the arm at `counts` (the optimum tables, full drive available)."""
    return Move(counts.copy(), purpose=Purpose.HOLD, path_id=path_id, final=True)
