"""Meaning-level validation: garbage that decodes is refused at the wire, naming the field.

Each crash measured on main before the bounds (issue 12) is pinned here: a MOTOR-CURRENTS
with rate_hz 0, a SIM-EVENT nested 1,000 deep, NaN angles, a DAC of 300, a forged
start-of-file — each decoded (or was applied) before and is refused (or harmless) now.
"""

from __future__ import annotations

import ast
import asyncio
import math
import re
from pathlib import Path
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.bus import Bus
from protocol.codec import MESSAGE_TYPES, check, decode, encode
from protocol.errors import DecodeError, RegisterError
from protocol.g64.memory import MemoryRegisterMap
from protocol.g64.remote import RemoteRegisterMap, serve_register_map
from protocol.messages import (
    CONTENT_TRAJECTORY,
    G64Reply,
    G64Request,
    Message,
    MotorCurrents,
    SimEvent,
    State,
    Task,
    TaskResult,
)
from protocol.transfer import TransferReceiver, TransferSender, decode_locus
from protocol.transport.memory import MemoryTransport
from protocol.zenoh_cli_decoder import describe
from tests.protocol.strategies import any_message, any_wild_message, message_of

ROOT = Path(__file__).resolve().parents[2]


def _state(**change: Any) -> State:
    fields: dict[str, Any] = {
        "t": 1.0,
        "q_deg": (0.0, 0.0, 180.0),
        "target_deg": (0.0, 0.0, 180.0),
        "dacs": (128, 128, 128),
        "mode": "idle-task",
        "path_id": 0,
        "move": 0,
    }
    return State(**(fields | change))


def _nested(depth: int) -> dict[str, object]:
    tree: dict[str, object] = {}
    for _ in range(depth):
        tree = {"a": tree}
    return tree


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (MotorCurrents(1.0, 0.0, ((0.1, 0.2, 0.3),)), "motor-currents.rate_hz"),
        (MotorCurrents(1.0, math.inf, ()), "motor-currents.rate_hz"),
        (MotorCurrents(1.0, 1000.0, ((0.1, math.nan, 0.3),)), "motor-currents.samples[0][1]"),
        (SimEvent(1.0, "collision", _nested(1000)), "sim-event.detail"),
        (SimEvent(1.0, "collision", {"depth_mm": math.nan}), "sim-event.detail.depth_mm"),
        (_state(q_deg=(math.nan, 0.0, 180.0)), "state.q_deg[0]"),
        (_state(t=math.inf), "state.t"),
        (_state(dacs=(128, 300, 128)), "state.dacs[1]"),
        (_state(mode="dancing"), "state.mode"),
        (_state(path_id=-1), "state.path_id"),
        (Task(1, (0.0, 0.0, math.nan)), "task.goal_deg[2]"),
        (Task(1, (0.0, 0.0, 200.0)), "task.goal_deg[2]"),  # θ3 ∈ [90, 180]
        (Task(1, (0.0, 0.0, 180.0), via_deg=((151.0, 0.0, 180.0),)), "task.via_deg[0][0]"),
        (Task(1, (0.0, 0.0, 180.0), via_deg=((0.0, 0.0, 180.0),) * 257), "task.via_deg"),
        (TaskResult(1, True, path_deg=((0.0, -31.0, 180.0),)), "task-result.path_deg[0][1]"),
        (G64Request(1, writes=((0xAF404, 300),)), "g64-request.writes[0][1]"),
        (G64Request(1, reads=(2**40,)), "g64-request.reads[0]"),
        (G64Request(1, reads=(0xAF400,) * 65), "g64-request.reads"),
        (G64Reply(-5), "g64-reply.req_id"),
        (G64Reply(1, data=bytes(65)), "g64-reply.data"),
    ],
)
def test_garbage_by_meaning_is_refused_naming_the_field(msg: Message, field: str) -> None:
    payload = encode(msg)  # encoding checks types only: the sender is never the one to crash
    with pytest.raises(DecodeError, match="^" + re.escape(field)):
        decode(payload)
    with pytest.raises(DecodeError):
        check(msg)


def test_readings_allow_overshoot_and_uncalibrated_counters() -> None:
    # a servo overshoot reads 180.01°; before calibration the counters' zero is anywhere
    for q in ((0.0, 0.0, 180.01), (409.6, -394.8, 600.0)):
        assert decode(encode(_state(q_deg=q))) == _state(q_deg=q)
    with pytest.raises(DecodeError, match="task.goal_deg"):
        decode(encode(Task(1, (0.0, 0.0, 180.01))))  # but nobody may ask for it


def test_unknown_height_is_allowed_in_sim_detail() -> None:
    msg = SimEvent(1.0, "obstacle-added", {"obstacle": {"height_mm": math.inf}})
    assert decode(encode(msg)) == msg


@pytest.mark.parametrize(
    "value",
    [msgpack.Timestamp(1, 2), msgpack.ExtType(7, b"x")],
    ids=["timestamp", "ext"],
)
def test_extension_types_are_refused(value: object) -> None:
    payload = msgpack.packb(
        {"v": 1, "c": "sim-event", "t": 1.0, "kind": "x", "detail": {"a": value}}
    )
    with pytest.raises(DecodeError, match="extension type"):
        decode(payload)
    assert describe("workcell/rm501/sim/operator/sim-event", payload).startswith("<undecodable")


def test_msgpack_limits_refuse_huge_arrays_before_building_them() -> None:
    rows = [[0.0, 0.0, 0.0]] * 10_001
    payload = msgpack.packb(
        {"v": 1, "c": "motor-currents", "t0": 1.0, "rate_hz": 1.0, "samples": rows}
    )
    with pytest.raises(DecodeError, match="not msgpack"):
        decode(payload)


def test_locus_moves_are_inside_the_joint_limits() -> None:
    body = msgpack.packb(
        {
            "v": 1,
            "path_id": 1,
            "task_id": 0,
            "moves": [[0.0, 0.0, 180.0, 1, 1.0], [0.0, 0.0, math.nan, 1, 1.0]],
        }
    )
    with pytest.raises(DecodeError, match=r"locus.moves\[1\]\[2\]"):
        decode_locus(body)
    body = msgpack.packb({"v": 1, "path_id": 1, "task_id": 0, "moves": [[0.0, 0.0, 180.0, 1, 0.0]]})
    with pytest.raises(DecodeError, match=r"locus.moves\[0\]\[4\]"):  # speed 0: never arrives
        decode_locus(body)
    body = msgpack.packb({"v": 1, "path_id": -1, "task_id": 0, "moves": []})
    with pytest.raises(DecodeError, match="locus.path_id"):
        decode_locus(body)


def test_forged_start_of_file_from_another_sender_leaves_the_transfer_in_flight() -> None:
    body = bytes(range(256)) * 20
    planner = TransferSender().messages(CONTENT_TRAJECTORY, body, chunk_bytes=1000)
    forged = TransferSender(first_id=planner[0].transfer_id).messages(  # type: ignore[attr-defined]
        CONTENT_TRAJECTORY, b"stop here", chunk_bytes=1000
    )
    rx = TransferReceiver(CONTENT_TRAJECTORY)
    out = [rx.offer(m, "planner") for m in planner[:3]]
    out += [rx.offer(forged[0], "operator")]  # SOF with the same id, mid-transfer
    out += [rx.offer(forged[1], "operator")]  # and a chunk that would fit the planner's seq
    out += [rx.offer(m, "planner") for m in planner[3:]]
    assert out[-1] == body and out[:-1] == [None] * (len(out) - 1)
    assert rx.stats.completed == 1 and rx.stats.dropped == 0
    assert rx.offer(forged[2], "operator") == b"stop here"  # the other sender's own transfer


async def test_remote_register_map_refuses_a_dac_over_255_at_once() -> None:
    async with MemoryTransport("bounds-g64") as t:
        sim, controller = Bus(t, party="sim"), Bus(t, party="controller")
        regmap = MemoryRegisterMap()
        async with RemoteRegisterMap(controller, "rm501", timeout_s=0.5) as remote:
            server = asyncio.create_task(serve_register_map(sim, regmap), name="bounds.g64")
            try:
                with pytest.raises(RegisterError, match=r"writes\[0\]\[1\]: 300"):
                    await remote.write({0xAF404: 300})
                assert regmap.cycles == 0
            finally:
                server.cancel()
                await asyncio.gather(server, return_exceptions=True)


# ------------------------------------------------------------------ properties


@settings(deadline=None)
@given(any_wild_message)
def test_any_typed_message_decodes_within_bounds_or_is_refused_naming_its_field(
    msg: Message,
) -> None:
    """NaN, ±inf, negative ids, huge numbers: decode returns a message inside every bound,
    or raises a DecodeError that starts with the message's code and field."""
    payload = encode(msg)
    try:
        back = decode(payload)
    except DecodeError as err:
        assert str(err).startswith(f"{msg.code.value}.")
        with pytest.raises(DecodeError):
            check(msg)
        return
    check(back)
    assert back == msg


@settings(deadline=None)
@given(
    st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(2**64), 2**64),
    st.sampled_from(sorted(MESSAGE_TYPES, key=lambda c: c.value)),
    st.data(),
)
def test_any_number_in_any_numeric_field_is_checked(value: float, code: Any, data: Any) -> None:
    """Put one wild number into a numeric field of a valid message's wire form."""
    msg = data.draw(message_of(MESSAGE_TYPES[code]))
    wire = msgpack.unpackb(encode(msg))
    numeric = [
        k
        for k, v in wire.items()
        if isinstance(v, int | float) and not isinstance(v, bool) and k != "v"
    ]
    if not numeric:
        return
    wire[data.draw(st.sampled_from(numeric))] = value
    try:
        payload = msgpack.packb(wire)
    except OverflowError:  # beyond msgpack's 64-bit integers: cannot be sent at all
        return
    try:
        back = decode(payload)
    except DecodeError:
        return
    check(back)
    assert not any(isinstance(v, float) and not math.isfinite(v) for v in vars_of(back))


def vars_of(msg: Message) -> list[object]:
    """Scalar field values of a message (one level: the numeric fields the test above sets)."""
    return [getattr(msg, name) for name in msg.__dataclass_fields__]  # type: ignore[attr-defined]


@settings(deadline=None)
@given(message_of(G64Reply), st.binary(max_size=80), st.integers(-(2**63), 2**63 - 1))
def test_g64_replies_decode_within_bounds_or_are_refused(
    reply: Message, data: bytes, req_id: int
) -> None:
    wire = msgpack.unpackb(encode(reply))
    wire |= {"data": data, "req_id": req_id}
    try:
        back = decode(msgpack.packb(wire))
    except DecodeError as err:
        assert str(err).startswith("g64-reply.")
        assert len(data) > 64 or req_id < 0
        return
    assert isinstance(back, G64Reply) and back.data == data and back.req_id == req_id


@settings(deadline=None)
@given(
    st.one_of(
        st.binary(max_size=300),
        any_message.map(encode),
        any_wild_message.map(encode),
        st.recursive(
            st.none() | st.integers() | st.floats() | st.text(max_size=5),
            lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner),
        ).map(lambda v: msgpack.packb(v) if _packable(v) else b""),
    ),
    st.sampled_from(
        [
            "workcell/rm501/sim/operator/sim-event",
            "workcell/rm501/planner/controller/stop",
            "not/a/key",
            "",
        ]
    ),
)
def test_zenoh_cli_decoder_never_raises(payload: bytes, key: str) -> None:
    line = describe(key, payload)
    assert isinstance(line, str) and "\n" not in line


def _packable(value: object) -> bool:
    try:
        msgpack.packb(value)
    except (OverflowError, TypeError, ValueError):
        return False
    return True


def test_zenoh_cli_decoder_describes_deep_huge_and_foreign_payloads() -> None:
    key = "workcell/rm501/sim/operator/sim-event"
    for payload in (
        msgpack.packb({"v": 1, "c": "sim-event", "t": 1.0, "kind": "x", "detail": _nested(1000)}),
        b"\x91" * 5000,  # past msgpack's own stack
        bytes(5 << 20),  # over MAX_PAYLOAD_BYTES
        msgpack.packb(
            {"v": 1, "c": "sim-event", "t": 1.0, "kind": "x", "detail": msgpack.Timestamp(0, 1)}
        ),
    ):
        assert describe(key, payload).startswith("<undecodable: ")
    assert describe(key, "not bytes").startswith("<undescribable: ")  # type: ignore[arg-type]


# ------------------------------------------------------------------ layering


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_protocol_imports_only_the_leaf_modules_of_cell_and_cell_no_protocol() -> None:
    """protocol → cell.robot (joint limits), cell.grid (the BLOCKED body's grid); those two
    import nothing of protocol, so there is no cycle, and the zenoh-cli plugin stays light."""
    from_protocol = {
        m
        for p in (ROOT / "protocol").rglob("*.py")
        for m in _imports(p)
        if m.split(".")[0] == "cell"
    }
    assert from_protocol <= {"cell.robot", "cell.grid"}
    for leaf in ("robot", "grid"):
        assert {m.split(".")[0] for m in _imports(ROOT / "cell" / f"{leaf}.py")} <= {
            "__future__",
            "dataclasses",
            "numpy",
            "cell",
            "math",
            "typing",
            "collections",
        }
    for p in (ROOT / "cell").rglob("*.py"):
        assert not any(m.split(".")[0] == "protocol" for m in _imports(p)), p
