"""The wire: message codes, payload schemas, key-expressions, codecs, transports, G64 map.

The public names are re-exported here; see protocol/PROTOCOL.md for the wire format.
The package adds no logging handlers (only a daemon's `__main__` configures logging).
"""

from __future__ import annotations

import logging

from protocol.bus import Bus, Envelope
from protocol.codec import MAX_PAYLOAD_BYTES, MESSAGE_TYPES, decode, encode
from protocol.codes import CODE_NUMBERS, CODES_BY_NUMBER, PARTIES, Code
from protocol.errors import (
    DecodeError,
    FramingError,
    LinkClosed,
    LinkTimeout,
    RegisterError,
    TransferError,
    TransportError,
    WorkcellError,
)
from protocol.keys import DEFAULT_CELL, Key, addressed_to, alive, everything, key, parse
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    SCHEMA_VERSION,
    AllClear,
    Blocked,
    Collision,
    EndOfFile,
    EnvironmentChanged,
    Frame,
    G64Reply,
    G64Request,
    LutChange,
    Message,
    MotorCurrents,
    MoveFlags,
    NewDemand,
    Q,
    RobotEntering,
    RobotLeaving,
    SimEvent,
    StartOfFile,
    State,
    Stop,
    Task,
    TaskResult,
    Trajectory,
    ViaPoint,
)
from protocol.transfer import (
    Locus,
    LocusMove,
    TransferReceiver,
    TransferSender,
    decode_blocked,
    decode_locus,
    encode_blocked,
    encode_locus,
)
from protocol.transport import Sample, Transport, TransportStats, open_transport

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "AllClear",
    "Blocked",
    "Bus",
    "CODES_BY_NUMBER",
    "CODE_NUMBERS",
    "CONTENT_BLOCKED",
    "CONTENT_TRAJECTORY",
    "Code",
    "Collision",
    "DEFAULT_CELL",
    "DecodeError",
    "EndOfFile",
    "Envelope",
    "EnvironmentChanged",
    "Frame",
    "FramingError",
    "G64Reply",
    "G64Request",
    "Key",
    "LinkClosed",
    "LinkTimeout",
    "Locus",
    "LocusMove",
    "LutChange",
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "Message",
    "MotorCurrents",
    "MoveFlags",
    "NewDemand",
    "PARTIES",
    "Q",
    "RegisterError",
    "RobotEntering",
    "RobotLeaving",
    "SCHEMA_VERSION",
    "Sample",
    "SimEvent",
    "StartOfFile",
    "State",
    "Stop",
    "Task",
    "TaskResult",
    "Trajectory",
    "TransferError",
    "TransferReceiver",
    "TransferSender",
    "Transport",
    "TransportError",
    "TransportStats",
    "ViaPoint",
    "WorkcellError",
    "addressed_to",
    "alive",
    "decode",
    "decode_blocked",
    "decode_locus",
    "encode",
    "encode_blocked",
    "encode_locus",
    "everything",
    "key",
    "open_transport",
    "parse",
]
