"""Codec: every message round-trips; bad input raises DecodeError naming the problem."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.codec import MAX_PAYLOAD_BYTES, MESSAGE_TYPES, decode, encode
from protocol.codes import Code
from protocol.errors import DecodeError
from protocol.messages import Frame, LutChange, MoveFlags, State, Task
from tests.protocol.strategies import any_message


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(any_message)
def test_every_message_round_trips(msg: object) -> None:
    assert decode(encode(msg)) == msg  # type: ignore[arg-type]


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.binary(max_size=200))
def test_garbage_decodes_or_raises_decode_error(data: bytes) -> None:
    try:
        msg = decode(data)
    except DecodeError:
        return
    assert type(msg) in MESSAGE_TYPES.values()


def test_every_code_has_a_message_class() -> None:
    assert set(MESSAGE_TYPES) == set(Code)


def test_wire_form_is_a_versioned_map_with_flags_as_int() -> None:
    msg = LutChange(move=3, flags=MoveFlags.VITAL | MoveFlags.CHANGE_LUT, joint=2, gain=0.5)
    wire = msgpack.unpackb(encode(msg))
    assert wire == {
        "v": 1,
        "c": "lut-change",
        "move": 3,
        "flags": 0x81,
        "joint": 2,
        "gain": 0.5,
        "creep": 0.0,
    }


def test_a_state_without_the_cycle_counters_decodes_with_zeros() -> None:
    """An older controller's STATE (no missed_cycles / overruns / watchdog_trips) still decodes."""
    old = {
        "v": 1,
        "c": "state",
        "t": 1.0,
        "q_deg": [0.0, 0.0, 180.0],
        "target_deg": [0.0, 0.0, 180.0],
        "dacs": [128, 128, 128],
        "mode": "idle-task",
        "path_id": 0,
        "move": 0,
    }
    msg = decode(msgpack.packb(old))
    assert isinstance(msg, State)
    assert (msg.missed_cycles, msg.overruns, msg.watchdog_trips) == (0, 0, 0)
    new = msgpack.unpackb(encode(dataclasses.replace(msg, watchdog_trips=2)))
    assert new == {**old, "missed_cycles": 0, "overruns": 0, "watchdog_trips": 2}


def test_encode_coerces_numpy_at_the_boundary() -> None:
    msg = State(
        t=1.0,
        q_deg=np.array([1.0, 2.0, 3.0]),
        target_deg=(0, 0, 180),
        dacs=tuple(np.full(3, 128)),  # type: ignore[arg-type]
        mode="idle-task",
        path_id=0,
        move=0,
    )
    back = decode(encode(msg))
    assert isinstance(back, State)
    assert back.q_deg == (1.0, 2.0, 3.0) and back.dacs == (128, 128, 128)
    assert all(type(v) is int for v in back.dacs)


def test_encode_rejects_wrong_types() -> None:
    with pytest.raises(TypeError, match=r"task.goal_deg\[1\]"):
        encode(Task(task_id=1, goal_deg=(0.0, "up", 180.0)))  # type: ignore[arg-type]


def _wire(**fields: object) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\xc1", "not msgpack"),
        (_wire(v=1, c="stop", reason="x") + b"\x00", "not msgpack"),
        (msgpack.packb([1, 2]), "expected a msgpack map"),
        (_wire(v=2, c="stop", reason="x"), "schema version 2"),
        (_wire(c="stop", reason="x"), "schema version None"),
        (_wire(v=1, c="teleport", reason="x"), "unknown message code 'teleport'"),
        (_wire(v=1, c="stop", reason=5), r"stop.reason: expected a string, got int"),
        (_wire(v=1, c="stop"), r"missing field\(s\) \['reason'\]"),
        (_wire(v=1, c="stop", reason="x", speed=3), r"unknown field\(s\) \['speed'\]"),
        (_wire(v=1, c="robot-entering", q_deg=[1.0, 2.0]), "expected 3 items"),
        (_wire(v=1, c="lut-change", move=1, flags=256, joint=0), "fit a byte"),
        (_wire(v=1, c="lut-change", move=True, flags=1, joint=0), "expected an integer, got bool"),
        (_wire(v=1, c="all-clear", frame_t="now"), "expected a number"),
    ],
)
def test_bad_payloads_are_rejected_clearly(payload: bytes, match: str) -> None:
    with pytest.raises(DecodeError, match=match):
        decode(payload)


def test_expected_code_must_match() -> None:
    with pytest.raises(DecodeError, match="'stop' where 'all-clear' was expected"):
        decode(_wire(v=1, c="stop", reason="x"), expected=Code.ALL_CLEAR)


def test_oversize_is_rejected_but_a_large_frame_fits() -> None:
    frame = Frame(seq=1, t=0.0, width=640, height=480, encoding="gray8", data=bytes(640 * 480))
    assert decode(encode(frame)) == frame
    assert MAX_PAYLOAD_BYTES >= 1 << 20
    with pytest.raises(DecodeError, match="exceeds"):
        decode(bytes(MAX_PAYLOAD_BYTES + 1))
