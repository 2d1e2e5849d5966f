"""The interrupt codes of the original RS-232 links (§3.4, §7.3), as message names.

The names are the protocol's (docs/ARCHITECTURE.md §4): extend the catalogue, don't rename it.
Each code has a one-byte number for the serial framing; the numbers are stable.
"""

from __future__ import annotations

from enum import StrEnum


class Code(StrEnum):
    """Every message of the cell; the value is the last part of its key-expression."""

    START_OF_FILE = "start-of-file"
    BLOCKED = "blocked"
    END_OF_FILE = "end-of-file"
    ENVIRONMENT_CHANGED = "environment-changed"
    ALL_CLEAR = "all-clear"
    ROBOT_ENTERING = "robot-entering"
    ROBOT_LEAVING = "robot-leaving"
    TRAJECTORY = "trajectory"
    LUT_CHANGE = "lut-change"
    STOP = "stop"
    VIA_POINT = "via-point"
    NEW_DEMAND = "new-demand"
    COLLISION = "collision"
    STATE = "state"
    MOTOR_CURRENTS = "motor-currents"
    TASK = "task"
    # Extensions beyond the 1990 catalogue.
    TASK_RESULT = "task-result"
    FRAME = "frame"
    SIM_EVENT = "sim-event"
    G64_REQUEST = "g64-request"
    G64_REPLY = "g64-reply"
    WORLD_REQUEST = "world-request"

    @property
    def number(self) -> int:
        """The code's byte on a serial line."""
        return CODE_NUMBERS[self]


CODE_NUMBERS: dict[Code, int] = {code: i + 1 for i, code in enumerate(Code)}
CODES_BY_NUMBER: dict[int, Code] = {n: c for c, n in CODE_NUMBERS.items()}

PARTIES: tuple[str, ...] = ("vision", "planner", "controller", "sim", "operator", "bridge")
"""Who may appear as <from> or <to> in a key-expression."""
