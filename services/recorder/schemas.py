"""What goes into a recording: the wire channels' schemas and the derived JSON views.

Two kinds of channel (README.md, "Channels"):

* a **wire channel** per key: the message's msgpack payload exactly as it travelled,
  `message_encoding` "msgpack", with a JSON Schema of the msgpack map generated from the
  message's dataclass in `protocol.messages` (so the schema cannot drift from the codec);
* **derived channels**, JSON with schemas a viewer knows: the camera as
  `foxglove.RawImage` / `foxglove.CompressedImage`, the arm as `workcell.JointState`, vision's
  world (the BLOCKED units it sent) as `workcell.World`, and a few event streams.  They
  are for looking at; replay never reads them.

Everything here is pure: the writer thread (`services.recorder.record`) calls it.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from protocol import messages
from protocol.codec import MESSAGE_TYPES
from protocol.codes import Code
from protocol.messages import (
    SCHEMA_VERSION,
    AllClear,
    EnvironmentChanged,
    Frame,
    Message,
    MoveFlags,
    SimEvent,
    State,
)
from protocol.transfer import Locus

WIRE_ENCODING: Final = "msgpack"
"""The wire channels' message encoding (MCAP's registry name for msgpack)."""
JSON_ENCODING: Final = "json"
SCHEMA_ENCODING: Final = "jsonschema"

KIND: Final = "workcell.kind"
"""Channel metadata key: "wire" (replayable, the payload as it travelled) or "derived"."""
WIRE: Final = "wire"
DERIVED: Final = "derived"

TIME_FIELDS: Final = ("t", "t0")
"""A message's own time (its MCAP publish_time), when its class has one of these fields:
when the sender took the reading (STATE, FRAME, VIA-POINT, MOTOR-CURRENTS' first sample …).
`frame_t` of ENVIRONMENT-CHANGED / ALL-CLEAR is the camera frame's time, not when the
message was sent, so it is not used."""

ARM_JOINTS: Final = ("theta1", "theta2", "theta3")

Json = dict[str, Any]


# -- wire channels ------------------------------------------------------------------------


def _hint_schema(hint: Any) -> Json:
    """The JSON Schema of one field's msgpack value, from its type hint."""
    if hint is bool:
        return {"type": "boolean"}
    if hint is int or hint is MoveFlags:
        return {"type": "integer"}
    if hint is float:
        return {"type": "number"}
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"description": "bytes (msgpack bin)"}
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _hint_schema(args[0])}
        return {
            "type": "array",
            "prefixItems": [_hint_schema(a) for a in args],
            "minItems": len(args),
            "maxItems": len(args),
        }
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_hint_schema(a) for a in args]}
    if hint is type(None):
        return {"type": "null"}
    if origin is dict:
        return {"type": "object"}
    raise TypeError(f"no JSON Schema for type {hint!r}")


def wire_schema(code: Code) -> Json:
    """The JSON Schema of `code`'s msgpack map `{"v": 1, "c": code, ...fields}`."""
    cls = MESSAGE_TYPES[code]
    hints = typing.get_type_hints(cls, vars(messages))
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    properties: Json = {"v": {"const": SCHEMA_VERSION}, "c": {"const": code.value}}
    properties |= {f.name: _hint_schema(hints[f.name]) for f in fields}
    required = ["v", "c"] + [
        f.name
        for f in fields
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    return {
        "title": wire_schema_name(code),
        "description": (cls.__doc__ or "").strip().split("\n")[0],
        "type": "object",
        "properties": properties,
        "required": required,
    }


def wire_schema_name(code: Code) -> str:
    """`workcell.State`, `workcell.StartOfFile` …: the wire schema's name."""
    return f"workcell.{MESSAGE_TYPES[code].__name__}"


@functools.cache
def time_field(code: Code) -> str | None:
    """The field holding the message's own time (`TIME_FIELDS`), if its class has one."""
    names = {f.name for f in dataclasses.fields(MESSAGE_TYPES[code])}  # type: ignore[arg-type]
    return next((name for name in TIME_FIELDS if name in names), None)


def message_time_ns(msg: Message) -> int | None:
    """The message's own time in ns since the epoch, if it carries one."""
    name = time_field(msg.code)
    if name is None:
        return None
    t = float(getattr(msg, name))
    return round(t * 1e9) if math.isfinite(t) and t >= 0 else None


# -- derived channels ---------------------------------------------------------------------

_TIME: Final[Json] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}
_BASE64: Final[Json] = {"type": "string", "contentEncoding": "base64"}
_Q: Final[Json] = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}


def _object(title: str, description: str, properties: Json) -> Json:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"timestamp": _TIME, **properties},
    }


DERIVED_SCHEMAS: Final[dict[str, Json]] = {
    "foxglove.RawImage": _object(
        "foxglove.RawImage",
        "A raw image",
        {
            "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "encoding": {"type": "string"},
            "step": {"type": "integer", "minimum": 0, "description": "bytes per row"},
            "data": _BASE64,
        },
    ),
    "foxglove.CompressedImage": _object(
        "foxglove.CompressedImage",
        "A compressed image",
        {"frame_id": {"type": "string"}, "format": {"type": "string"}, "data": _BASE64},
    ),
    "workcell.JointState": _object(
        "workcell.JointState",
        "The arm as the controller reports it (STATE): joints θ1 base, θ2 shoulder, θ3 elbow",
        {
            "name": {"type": "array", "items": {"type": "string"}},
            "position_deg": _Q,
            "target_deg": _Q,
            "dacs": {"type": "array", "items": {"type": "integer"}},
            "mode": {"type": "string"},
            "path_id": {"type": "integer"},
            "move": {"type": "integer"},
        },
    ),
    "workcell.World": _object(
        "workcell.World",
        "A complete BLOCKED transfer from vision: its dynamic obstacles in joint space",
        {
            "transfer_id": {"type": "integer"},
            "step_deg": {"type": "number"},
            "shape": {"type": "array", "items": {"type": "integer"}},
            "blocked_units": {"type": "integer"},
            "blocked_by_theta1": {
                "type": "array",
                "items": {"type": "integer"},
                "description": "BLOCKED units per θ1 grid slice, from the lower limit up",
            },
        },
    ),
    "workcell.Path": _object(
        "workcell.Path",
        "A complete trajectory locus from the planner to the controller",
        {
            "path_id": {"type": "integer"},
            "task_id": {"type": "integer"},
            "moves_deg": {"type": "array", "items": _Q},
            "vital": {"type": "array", "items": {"type": "boolean"}},
        },
    ),
    "workcell.Event": _object(
        "workcell.Event",
        "One event: vision's ENVIRONMENT-CHANGED / ALL-CLEAR, a SIM-EVENT, a liveliness change",
        {
            "source": {"type": "string"},
            "kind": {"type": "string"},
            "detail": {"type": "object"},
        },
    ),
}
"""Every derived channel's schema, by name (the Foxglove ones as Foxglove names them)."""


@dataclass(frozen=True, slots=True)
class View:
    """One derived message: its topic, schema name and JSON object."""

    topic: str
    schema: str
    value: Json


def stamp(t_ns: int) -> Json:
    """A Foxglove time from ns since the epoch."""
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def topic(cell: str, name: str) -> str:
    """A derived channel's topic, `/<cell>/<name>`: a leading slash, never a wire key."""
    return f"/{cell}/{name}"


def jsonable(value: Any) -> Any:
    """A msgpack value as strict JSON: bytes as base64, non-finite floats as strings
    (an unknown height is `inf`)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def image_view(cell: str, frame: Frame, t_ns: int) -> View | None:
    """The camera frame as a Foxglove image; None if its size does not match its data."""
    if frame.encoding == "gray8":
        if len(frame.data) != frame.width * frame.height:
            return None
        value: Json = {
            "timestamp": stamp(t_ns),
            "frame_id": "camera",
            "width": frame.width,
            "height": frame.height,
            "encoding": "mono8",
            "step": frame.width,
            "data": base64.b64encode(frame.data).decode("ascii"),
        }
        return View(topic(cell, "camera/image"), "foxglove.RawImage", value)
    value = {
        "timestamp": stamp(t_ns),
        "frame_id": "camera",
        "format": frame.encoding,
        "data": base64.b64encode(frame.data).decode("ascii"),
    }
    return View(topic(cell, "camera/image"), "foxglove.CompressedImage", value)


def joint_state_view(cell: str, state: State, t_ns: int) -> View:
    """The controller's STATE as a joint state."""
    value: Json = {
        "timestamp": stamp(t_ns),
        "name": list(ARM_JOINTS),
        "position_deg": list(state.q_deg),
        "target_deg": list(state.target_deg),
        "dacs": list(state.dacs),
        "mode": state.mode,
        "path_id": state.path_id,
        "move": state.move,
    }
    return View(topic(cell, "arm/joint_state"), "workcell.JointState", value)


def world_view(
    cell: str,
    transfer_id: int,
    step_deg: float,
    units: npt.NDArray[np.bool_] | None,
    t_ns: int,
) -> View:
    """A complete BLOCKED transfer of vision as a summary (the units themselves are on the
    wire channel); `units` None: the empty transfer, no obstacles."""
    value: Json = {
        "timestamp": stamp(t_ns),
        "transfer_id": transfer_id,
        "step_deg": step_deg,
        "shape": [] if units is None else list(units.shape),
        "blocked_units": 0 if units is None else int(units.sum()),
        "blocked_by_theta1": []
        if units is None
        else [int(n) for n in units.reshape(units.shape[0], -1).sum(axis=1)],
    }
    return View(topic(cell, "vision/world"), "workcell.World", value)


def path_view(cell: str, locus: Locus, t_ns: int) -> View:
    """A complete trajectory locus."""
    value: Json = {
        "timestamp": stamp(t_ns),
        "path_id": locus.path_id,
        "task_id": locus.task_id,
        "moves_deg": [list(m.q_deg) for m in locus.moves],
        "vital": [bool(m.flags & MoveFlags.VITAL) for m in locus.moves],
    }
    return View(topic(cell, "planner/path"), "workcell.Path", value)


def event_view(cell: str, name: str, source: str, kind: str, detail: Json, t_ns: int) -> View:
    """One event on the `/<cell>/<name>` event channel."""
    value: Json = {"timestamp": stamp(t_ns), "source": source, "kind": kind, "detail": detail}
    return View(topic(cell, name), "workcell.Event", value)


def message_views(cell: str, sender: str, msg: Message, t_ns: int) -> list[View]:
    """The derived views of one decoded message (transfers are assembled by the writer)."""
    if isinstance(msg, Frame):
        image = image_view(cell, msg, t_ns)
        return [image] if image is not None else []
    if isinstance(msg, State):
        return [joint_state_view(cell, msg, t_ns)]
    if isinstance(msg, EnvironmentChanged):
        detail: Json = {"seq": msg.seq, "reason": msg.reason, "frame_t": msg.frame_t}
        return [event_view(cell, "vision/events", sender, msg.code.value, detail, t_ns)]
    if isinstance(msg, AllClear):
        detail = {"frame_t": msg.frame_t}
        return [event_view(cell, "vision/events", sender, msg.code.value, detail, t_ns)]
    if isinstance(msg, SimEvent):
        return [event_view(cell, "sim/events", sender, msg.kind, jsonable(msg.detail), t_ns)]
    return []
