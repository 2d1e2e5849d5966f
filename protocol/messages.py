"""Typed messages of the catalogue (docs/ARCHITECTURE.md §4).  One frozen dataclass per code.

Every message is encoded by `protocol.codec` as a msgpack map
``{"v": SCHEMA_VERSION, "c": <code>, ...fields}``.  Angles are degrees, times are
seconds (Unix epoch unless noted), currents amperes.

Every field declares what it may mean — `field(metadata=bound(...))`, the vocabulary in
`protocol.bounds` — and `protocol.codec.decode` checks it: a message that decodes is
within its bounds (finite, inside the joint limits, bytes 0–255, bounded lengths).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntFlag, StrEnum
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from protocol.bounds import (
    APPROACH_MM,
    COMMANDED_DEG,
    CREEP,
    CURRENTS,
    DAC_ROWS,
    DACS,
    DATA,
    DETAIL,
    DURATION_MS,
    DURATION_S,
    FRAME_SIDE,
    G64_DATA,
    G64_READS,
    G64_WRITES,
    GAIN,
    ID,
    JOINT,
    MAX_TRANSFER_BYTES,
    MOVE,
    NAME,
    NAME_MAX,
    PATH_MAX,
    RATE_HZ,
    READING_DEG,
    REPEAT,
    TEXT,
    TIME,
    VIA_MAX,
    Blob,
    Each,
    Num,
    Text,
    bound,
)
from protocol.codes import Code

SCHEMA_VERSION = 1

Q = tuple[float, float, float]
"""A configuration (θ1, θ2, θ3) in degrees."""


def as_q(values: Sequence[float] | npt.NDArray[np.float64]) -> Q:
    """Three angles (a list, an array of shape (3,)) as a configuration tuple of floats."""
    return (float(values[0]), float(values[1]), float(values[2]))


class MoveFlags(IntFlag):
    """The §7.3 move flag byte, one per move of a trajectory locus.

    bit 0 VITAL: the via point must be reached (1 = vital, 0 = non-vital).
    bit 1 IRRELEVANT: for a non-vital move, the joint restarts in the same direction
          (irrelevant stop: keep a slow velocity); clear = unnecessary/irregular stop
          (restarts in the opposite direction: low-gain table).
    bit 7 CHANGE_LUT: switch the joint controller's look-up table for this move.
    """

    NONE = 0
    VITAL = 0x01
    IRRELEVANT = 0x02
    CHANGE_LUT = 0x80


class Message:
    """Base of all messages; `code` names the message on the wire."""

    code: ClassVar[Code]


CONTENT_BLOCKED = "blocked"
"""A transfer of BLOCKED units, vision → planner."""
CONTENT_TRAJECTORY = "trajectory"
"""A transfer of a trajectory locus, planner → controller."""

# Bounds of the fields below that belong to this catalogue (the rest: protocol.bounds).
CONTENT = Text(NAME_MAX, frozenset({CONTENT_BLOCKED, CONTENT_TRAJECTORY}))
TRANSFER_SIZE = Num(0, MAX_TRANSFER_BYTES)
"""A transfer's byte count, and its chunk count (a chunk holds at least a byte)."""
DIGEST = Blob(64)
"""A transfer digest (BLAKE2b-128 is 16 bytes; the receiver checks the exact length)."""
VIA = Each(VIA_MAX, COMMANDED_DEG)
VITAL = Each(VIA_MAX + 1)
PATH = Each(PATH_MAX, COMMANDED_DEG)


@dataclass(frozen=True, slots=True)
class StartOfFile(Message):
    """Opens a transfer.  `chunks` data messages follow, then END-OF-FILE.

    Args:
        transfer_id: unique per sender (monotonic counter).
        content: "blocked" or "trajectory".
        chunks: number of data chunks (0 = empty: "no obstacles" / "no trajectory").
        size: total body bytes.
        digest: BLAKE2b-128 of the whole body.
    """

    code: ClassVar[Code] = Code.START_OF_FILE
    transfer_id: int = field(metadata=bound(ID))
    content: str = field(metadata=bound(CONTENT))
    chunks: int = field(metadata=bound(TRANSFER_SIZE))
    size: int = field(metadata=bound(TRANSFER_SIZE))
    digest: bytes = field(metadata=bound(DIGEST))


@dataclass(frozen=True, slots=True)
class Blocked(Message):
    """One chunk of a blocked-node transfer body (see protocol/transfer.py for the body)."""

    code: ClassVar[Code] = Code.BLOCKED
    transfer_id: int = field(metadata=bound(ID))
    seq: int = field(metadata=bound(ID))
    data: bytes = field(metadata=bound(DATA))


@dataclass(frozen=True, slots=True)
class Trajectory(Message):
    """One chunk of a trajectory-locus transfer body."""

    code: ClassVar[Code] = Code.TRAJECTORY
    transfer_id: int = field(metadata=bound(ID))
    seq: int = field(metadata=bound(ID))
    data: bytes = field(metadata=bound(DATA))


@dataclass(frozen=True, slots=True)
class EndOfFile(Message):
    """Closes a transfer."""

    code: ClassVar[Code] = Code.END_OF_FILE
    transfer_id: int = field(metadata=bound(ID))


@dataclass(frozen=True, slots=True)
class EnvironmentChanged(Message):
    """Vision saw an obstacle appear, move or go (§3.4 a); a new locus is coming.

    Args:
        seq: vision's change counter.
        reason: "appeared", "moved", "removed".
        frame_t: timestamp of the first camera frame that showed the change.
    """

    code: ClassVar[Code] = Code.ENVIRONMENT_CHANGED
    seq: int = field(metadata=bound(ID))
    reason: str = field(metadata=bound(NAME))
    frame_t: float = field(metadata=bound(TIME))


@dataclass(frozen=True, slots=True)
class AllClear(Message):
    """The work cell is empty again (dark-pixel count below the background noise, §3.4)."""

    code: ClassVar[Code] = Code.ALL_CLEAR
    frame_t: float = field(metadata=bound(TIME))


@dataclass(frozen=True, slots=True)
class RobotEntering(Message):
    """The arm is about to pass under the camera (§3.4 c); `q_deg` is its configuration."""

    code: ClassVar[Code] = Code.ROBOT_ENTERING
    q_deg: Q = field(metadata=bound(READING_DEG))


@dataclass(frozen=True, slots=True)
class RobotLeaving(Message):
    """The arm has left the camera's area."""

    code: ClassVar[Code] = Code.ROBOT_LEAVING
    q_deg: Q = field(metadata=bound(READING_DEG))


@dataclass(frozen=True, slots=True)
class LutChange(Message):
    """§7.3: for move `move`, switch `joint`'s look-up table as `flags` says.

    Args:
        move: move number within the current locus (one byte on the 1990 wire).
        flags: the move flag byte.
        joint: 0 base, 1 shoulder, 2 elbow.
        gain: scale of the table (irregular stop: <1 lowers the gain).
        creep: preset output at zero error, 0..1 of full drive (irrelevant stop).
    """

    code: ClassVar[Code] = Code.LUT_CHANGE
    move: int = field(metadata=bound(MOVE))
    flags: MoveFlags
    joint: int = field(metadata=bound(JOINT))
    gain: float = field(default=1.0, metadata=bound(GAIN))
    creep: float = field(default=0.0, metadata=bound(CREEP))


@dataclass(frozen=True, slots=True)
class Stop(Message):
    """Stop the arm now (collision from the peak detector, §7.4a, or an operator)."""

    code: ClassVar[Code] = Code.STOP
    reason: str = field(metadata=bound(TEXT))


@dataclass(frozen=True, slots=True)
class ViaPoint(Message):
    """The controller passed via point `move` of locus `path_id`."""

    code: ClassVar[Code] = Code.VIA_POINT
    path_id: int = field(metadata=bound(ID))
    move: int = field(metadata=bound(MOVE))
    flags: MoveFlags
    q_deg: Q = field(metadata=bound(READING_DEG))
    t: float = field(metadata=bound(TIME))


@dataclass(frozen=True, slots=True)
class NewDemand(Message):
    """The controller generated the demand for move `move` (the next destination)."""

    code: ClassVar[Code] = Code.NEW_DEMAND
    path_id: int = field(metadata=bound(ID))
    move: int = field(metadata=bound(MOVE))
    flags: MoveFlags
    target_deg: Q = field(metadata=bound(READING_DEG))
    t: float = field(metadata=bound(TIME))


@dataclass(frozen=True, slots=True)
class Collision(Message):
    """A collision stop (§7.4): who detected it, which joint, where."""

    code: ClassVar[Code] = Code.COLLISION
    detector: str = field(metadata=bound(NAME))
    joint: int = field(metadata=bound(JOINT))
    q_deg: Q = field(metadata=bound(READING_DEG))
    t: float = field(metadata=bound(TIME))
    reason: str = field(metadata=bound(TEXT))


class ArmMode(StrEnum):
    """What the controller is doing: STATE's `mode` (services/controller/README.md has the
    state diagram)."""

    CALIBRATING = "calibrating"
    PARKING = "parking"
    """The straight move to park after calibration (then the idle task)."""
    PARKED = "parked"
    IDLE = "idle-task"
    FOLLOWING = "following"
    KEEPING_OUT = "keeping-out"
    """ENVIRONMENT-CHANGED: moving on, but holding before the camera's area, until a new locus."""
    FINISHING = "finishing"
    """The planner went mid-path: the current move is finished, then the arm holds."""
    HOLDING = "holding"
    SHUTTING_DOWN = "shutting-down"
    """SIGINT/SIGTERM: the straight move to park, then parked."""
    STOPPED = "stopped"
    BACKING_OFF = "backing-off"
    """After a collision stop (§9.6): back along the path just followed, then holding."""
    FAULT = "fault"


MODE = Text(NAME_MAX, frozenset(m.value for m in ArmMode))
"""STATE's mode: one of `ArmMode`."""


@dataclass(frozen=True, slots=True)
class State(Message):
    """Controller telemetry.

    Args:
        q_deg: the arm's configuration; not yet meaningful while `mode` is
            `ArmMode.CALIBRATING` (the encoders' zero is unknown until the limit switches).
        mode: an `ArmMode` value.
        path_id: the locus being followed (0 = none).
        move: current move number.
        missed_cycles: G64 bus cycles that failed since the controller started.
        overruns: servo deadlines the controller's clock skipped (cycles too late).
        watchdog_trips: drive watchdog trips the controller has seen (the board zeroed
            the DACs: no DAC write for ~3 periods).  The three counters are cumulative;
            a payload without them (an older sender) decodes as 0.
    """

    code: ClassVar[Code] = Code.STATE
    t: float = field(metadata=bound(TIME))
    q_deg: Q = field(metadata=bound(READING_DEG))
    target_deg: Q = field(metadata=bound(READING_DEG))
    dacs: tuple[int, int, int] = field(metadata=bound(DACS))
    mode: str = field(metadata=bound(MODE))
    path_id: int = field(metadata=bound(ID))
    move: int = field(metadata=bound(MOVE))
    missed_cycles: int = field(default=0, metadata=bound(ID))
    overruns: int = field(default=0, metadata=bound(ID))
    watchdog_trips: int = field(default=0, metadata=bound(ID))


@dataclass(frozen=True, slots=True)
class MotorCurrents(Message):
    """A batch of motor-current samples, rows t0 + i/rate_hz, columns base/shoulder/elbow (A).

    Args:
        dacs: the drive in force at each sample (the DAC registers, read back by the board
            that samples the currents), one row per sample; empty when the sender has none.
            It lets the Peak Detector tell a transient the drive explains from one it does
            not (§7.4c).
    """

    code: ClassVar[Code] = Code.MOTOR_CURRENTS
    t0: float = field(metadata=bound(TIME))
    rate_hz: float = field(metadata=bound(RATE_HZ))
    samples: tuple[tuple[float, float, float], ...] = field(metadata=bound(CURRENTS))
    dacs: tuple[tuple[int, int, int], ...] = field(default=(), metadata=bound(DAC_ROWS))


@dataclass(frozen=True, slots=True)
class Task(Message):
    """A task for the planner (§6.1): START (or the arm's position), via points, GOAL.

    Args:
        task_id: chosen by the sender, echoed in TASK-RESULT.
        goal_deg: the final configuration.
        start_deg: None = the arm's current configuration.
        via_deg: intermediate destinations in order.
        vital: one flag per move (len(via_deg) + 1); empty = all vital.
        repeat: how many times to run the task (the adapter learns across repetitions).
        approach_mm: if > 0, approach the goal from this far above, the last part at 1/3 speed
            (§6.2).
    """

    code: ClassVar[Code] = Code.TASK
    task_id: int = field(metadata=bound(ID))
    goal_deg: Q = field(metadata=bound(COMMANDED_DEG))
    start_deg: Q | None = field(default=None, metadata=bound(COMMANDED_DEG))
    via_deg: tuple[Q, ...] = field(default=(), metadata=bound(VIA))
    vital: tuple[bool, ...] = field(default=(), metadata=bound(VITAL))
    repeat: int = field(default=1, metadata=bound(REPEAT))
    approach_mm: float = field(default=0.0, metadata=bound(APPROACH_MM))


@dataclass(frozen=True, slots=True)
class TaskResult(Message):
    """The planner's answer to TASK: accepted with a plan, or refused with a reason."""

    code: ClassVar[Code] = Code.TASK_RESULT
    task_id: int = field(metadata=bound(ID))
    ok: bool
    reason: str = field(default="", metadata=bound(TEXT))
    path_deg: tuple[Q, ...] = field(default=(), metadata=bound(PATH))
    motion_time_s: float = field(default=0.0, metadata=bound(DURATION_S))
    plan_ms: float = field(default=0.0, metadata=bound(DURATION_MS))


@dataclass(frozen=True, slots=True)
class Frame(Message):
    """A camera frame (sim → vision).  `encoding`: "gray8" (raw rows) or "png"."""

    code: ClassVar[Code] = Code.FRAME
    seq: int = field(metadata=bound(ID))
    t: float = field(metadata=bound(TIME))
    width: int = field(metadata=bound(FRAME_SIDE))
    height: int = field(metadata=bound(FRAME_SIDE))
    encoding: str = field(metadata=bound(NAME))
    data: bytes = field(metadata=bound(DATA))


@dataclass(frozen=True, slots=True)
class SimEvent(Message):
    """Ground truth from the simulator for tests and reports (collision, scenario step).

    `kind`: "collision", "obstacle-added", "obstacle-moved", "obstacle-removed",
    "watchdog-tripped" (the drive watchdog zeroed the DACs: detail `t_sim_s`, `dacs`,
    `zeroed`); `detail` is free-form.
    """

    code: ClassVar[Code] = Code.SIM_EVENT
    t: float = field(metadata=bound(TIME))
    kind: str = field(metadata=bound(NAME))
    detail: dict[str, object] = field(default_factory=dict, metadata=bound(DETAIL))


@dataclass(frozen=True, slots=True)
class G64Request(Message):
    """One G64 bus cycle asked of a remote register map: apply `writes`, then read `reads`.

    Args:
        req_id: echoed in the reply; the client matches replies by it.
        writes: (address, byte) pairs, applied atomically.
        reads: addresses read after the writes, from one instant.
    """

    code: ClassVar[Code] = Code.G64_REQUEST
    req_id: int = field(metadata=bound(ID))
    writes: tuple[tuple[int, int], ...] = field(default=(), metadata=bound(G64_WRITES))
    reads: tuple[int, ...] = field(default=(), metadata=bound(G64_READS))


@dataclass(frozen=True, slots=True)
class G64Reply(Message):
    """The answer to G64-REQUEST: the bytes read, or `error` (nothing was written then)."""

    code: ClassVar[Code] = Code.G64_REPLY
    req_id: int = field(metadata=bound(ID))
    data: bytes = field(default=b"", metadata=bound(G64_DATA))
    error: str = field(default="", metadata=bound(TEXT))


@dataclass(frozen=True, slots=True)
class WorldRequest(Message):
    """Planner → vision: send me your current world again (docs/ARCHITECTURE.md §6a).

    Sender: the planner; recipient: vision.  The planner sends it while it has no world
    model from vision: at start, and once it sees vision again after losing it (a router
    outage, a restarted vision), repeated until a BLOCKED transfer arrives.  Vision answers
    with its latest BLOCKED transfer, or the empty one (SOF then EOF) when the bench is
    clear, and with nothing before it has seen its first picture (that one goes out anyway).

    Args:
        reason: why the planner asks, for the logs ("start", "vision is back", ...).
    """

    code: ClassVar[Code] = Code.WORLD_REQUEST
    reason: str = field(default="", metadata=bound(TEXT))
