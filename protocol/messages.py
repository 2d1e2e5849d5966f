"""Typed messages of the catalogue (DESIGN.md §4).  One frozen dataclass per code.

Every message is encoded by `protocol.codec` as a msgpack map
``{"v": SCHEMA_VERSION, "c": <code>, ...fields}``.  Angles are degrees, times are
seconds (Unix epoch unless noted), currents amperes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntFlag, StrEnum
from typing import ClassVar

from protocol.codes import Code

SCHEMA_VERSION = 1

Q = tuple[float, float, float]
"""A configuration (θ1, θ2, θ3) in degrees."""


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
    transfer_id: int
    content: str
    chunks: int
    size: int
    digest: bytes


@dataclass(frozen=True, slots=True)
class Blocked(Message):
    """One chunk of a blocked-node transfer body (see protocol/transfer.py for the body)."""

    code: ClassVar[Code] = Code.BLOCKED
    transfer_id: int
    seq: int
    data: bytes


@dataclass(frozen=True, slots=True)
class Trajectory(Message):
    """One chunk of a trajectory-locus transfer body."""

    code: ClassVar[Code] = Code.TRAJECTORY
    transfer_id: int
    seq: int
    data: bytes


@dataclass(frozen=True, slots=True)
class EndOfFile(Message):
    """Closes a transfer."""

    code: ClassVar[Code] = Code.END_OF_FILE
    transfer_id: int


@dataclass(frozen=True, slots=True)
class EnvironmentChanged(Message):
    """Vision saw an obstacle appear, move or go (§3.4 a); a new locus is coming.

    Args:
        seq: vision's change counter.
        reason: "appeared", "moved", "removed".
        frame_t: timestamp of the first camera frame that showed the change.
    """

    code: ClassVar[Code] = Code.ENVIRONMENT_CHANGED
    seq: int
    reason: str
    frame_t: float


@dataclass(frozen=True, slots=True)
class AllClear(Message):
    """The work cell is empty again (dark-pixel count below the background noise, §3.4)."""

    code: ClassVar[Code] = Code.ALL_CLEAR
    frame_t: float


@dataclass(frozen=True, slots=True)
class RobotEntering(Message):
    """The arm is about to pass under the camera (§3.4 c); `q_deg` is its configuration."""

    code: ClassVar[Code] = Code.ROBOT_ENTERING
    q_deg: Q


@dataclass(frozen=True, slots=True)
class RobotLeaving(Message):
    """The arm has left the camera's area."""

    code: ClassVar[Code] = Code.ROBOT_LEAVING
    q_deg: Q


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
    move: int
    flags: MoveFlags
    joint: int
    gain: float = 1.0
    creep: float = 0.0


@dataclass(frozen=True, slots=True)
class Stop(Message):
    """Stop the arm now (collision from the peak detector, §7.4a, or an operator)."""

    code: ClassVar[Code] = Code.STOP
    reason: str


@dataclass(frozen=True, slots=True)
class ViaPoint(Message):
    """The controller passed via point `move` of locus `path_id`."""

    code: ClassVar[Code] = Code.VIA_POINT
    path_id: int
    move: int
    flags: MoveFlags
    q_deg: Q
    t: float


@dataclass(frozen=True, slots=True)
class NewDemand(Message):
    """The controller generated the demand for move `move` (the next destination)."""

    code: ClassVar[Code] = Code.NEW_DEMAND
    path_id: int
    move: int
    flags: MoveFlags
    target_deg: Q
    t: float


@dataclass(frozen=True, slots=True)
class Collision(Message):
    """A collision stop (§7.4): who detected it, which joint, where."""

    code: ClassVar[Code] = Code.COLLISION
    detector: str
    joint: int
    q_deg: Q
    t: float
    reason: str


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
    FAULT = "fault"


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
    t: float
    q_deg: Q
    target_deg: Q
    dacs: tuple[int, int, int]
    mode: str
    path_id: int
    move: int
    missed_cycles: int = 0
    overruns: int = 0
    watchdog_trips: int = 0


@dataclass(frozen=True, slots=True)
class MotorCurrents(Message):
    """A batch of motor-current samples, rows t0 + i/rate_hz, columns base/shoulder/elbow (A)."""

    code: ClassVar[Code] = Code.MOTOR_CURRENTS
    t0: float
    rate_hz: float
    samples: tuple[tuple[float, float, float], ...]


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
    task_id: int
    goal_deg: Q
    start_deg: Q | None = None
    via_deg: tuple[Q, ...] = ()
    vital: tuple[bool, ...] = ()
    repeat: int = 1
    approach_mm: float = 0.0


@dataclass(frozen=True, slots=True)
class TaskResult(Message):
    """The planner's answer to TASK: accepted with a plan, or refused with a reason."""

    code: ClassVar[Code] = Code.TASK_RESULT
    task_id: int
    ok: bool
    reason: str = ""
    path_deg: tuple[Q, ...] = ()
    motion_time_s: float = 0.0
    plan_ms: float = 0.0


@dataclass(frozen=True, slots=True)
class Frame(Message):
    """A camera frame (sim → vision).  `encoding`: "gray8" (raw rows) or "png"."""

    code: ClassVar[Code] = Code.FRAME
    seq: int
    t: float
    width: int
    height: int
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class SimEvent(Message):
    """Ground truth from the simulator for tests and reports (collision, scenario step).

    `kind`: "collision", "obstacle-added", "obstacle-moved", "obstacle-removed",
    "watchdog-tripped" (the drive watchdog zeroed the DACs: detail `t_sim_s`, `dacs`,
    `zeroed`); `detail` is free-form.
    """

    code: ClassVar[Code] = Code.SIM_EVENT
    t: float
    kind: str
    detail: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class G64Request(Message):
    """One G64 bus cycle asked of a remote register map: apply `writes`, then read `reads`.

    Args:
        req_id: echoed in the reply; the client matches replies by it.
        writes: (address, byte) pairs, applied atomically.
        reads: addresses read after the writes, from one instant.
    """

    code: ClassVar[Code] = Code.G64_REQUEST
    req_id: int
    writes: tuple[tuple[int, int], ...] = ()
    reads: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class G64Reply(Message):
    """The answer to G64-REQUEST: the bytes read, or `error` (nothing was written then)."""

    code: ClassVar[Code] = Code.G64_REPLY
    req_id: int
    data: bytes = b""
    error: str = ""


@dataclass(frozen=True, slots=True)
class WorldRequest(Message):
    """Planner → vision: send me your current world again (DESIGN.md §6a, world continuity).

    Sender: the planner; recipient: vision.  The planner sends it while it has no world
    model from vision: at start, and once it sees vision again after losing it (a router
    outage, a restarted vision), repeated until a BLOCKED transfer arrives.  Vision answers
    with its latest BLOCKED transfer, or the empty one (SOF then EOF) when the bench is
    clear, and with nothing before it has seen its first picture (that one goes out anyway).

    Args:
        reason: why the planner asks, for the logs ("start", "vision is back", ...).
    """

    code: ClassVar[Code] = Code.WORLD_REQUEST
    reason: str = ""
