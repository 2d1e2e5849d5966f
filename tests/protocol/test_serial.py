"""Serial: COBS + CRC framing properties, and the transport over real pty pairs both ways."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.bus import Bus
from protocol.codec import encode
from protocol.codes import Code
from protocol.errors import DecodeError
from protocol.keys import alive
from protocol.messages import CONTENT_TRAJECTORY, AllClear, Message, MoveFlags, RobotEntering, Stop
from protocol.transfer import (
    Locus,
    LocusMove,
    TransferReceiver,
    TransferSender,
    decode_locus,
    encode_locus,
)
from protocol.transport import open_transport
from protocol.transport.framing import (
    FrameDecoder,
    LivelinessFrame,
    MessageFrame,
    cobs_decode,
    cobs_encode,
    crc16,
    frame,
    liveliness_content,
    message_content,
    parse_content,
)
from protocol.transport.serial import SerialTransport
from tests.protocol.conftest import PtyCable

TIMEOUT_S = 5.0
KEY = "workcell/rm501/planner/controller/stop"
PAYLOAD = encode(Stop("collision"))
GOOD = frame(message_content(KEY, PAYLOAD))
# Golden frame: a hardware implementation must emit exactly these bytes for STOP("collision").
GOLDEN_STOP_FRAME = bytes.fromhex(
    "00"
    "29"
    "0102030a05"
    "726d353031"  # delimiter, COBS code (40 bytes follow), type, parties, code, cell
    # msgpack {"v": 1, "c": "stop", "reason": "collision"}
    "83a17601a163a473746f70a6726561736f6ea9636f6c6c6973696f6e"
    "72b9"
    "00"  # CRC-16/CCITT-FALSE, delimiter
)


def _decoder() -> FrameDecoder:
    return FrameDecoder(4096)


def test_golden_frame_layout() -> None:
    content = message_content(KEY, PAYLOAD)
    assert content[:5] == bytes([0x01, 2, 3, Code.STOP.number, 5]) and content[5:10] == b"rm501"
    assert GOOD == GOLDEN_STOP_FRAME
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value


def test_cobs_known_vectors() -> None:
    assert cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert cobs_encode(b"\x00") == b"\x01\x01"
    assert cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255))


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.binary(max_size=2000))
def test_cobs_round_trip_has_no_zeros(data: bytes) -> None:
    stuffed = cobs_encode(data)
    assert 0 not in stuffed and cobs_decode(stuffed) == data
    assert len(stuffed) <= len(data) + len(data) // 254 + 1


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.binary(max_size=500))
def test_garbage_never_raises_and_the_next_good_frame_gets_through(garbage: bytes) -> None:
    decoder = _decoder()
    junk = decoder.feed(garbage)
    for (
        content
    ) in junk:  # only frames that passed their CRC may come out (astronomically unlikely here)
        with pytest.raises(DecodeError):
            parse_content(content)
    assert decoder.feed(GOOD) == [message_content(KEY, PAYLOAD)]


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.integers(0, len(GOOD) - 2))
def test_truncated_frame_is_dropped_and_the_link_resynchronises(cut: int) -> None:
    decoder = _decoder()
    out = decoder.feed(GOOD[:cut]) + decoder.feed(GOOD)
    assert out == [message_content(KEY, PAYLOAD)]


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.integers(8, 8 * len(GOOD) - 9))
def test_bit_flipped_frame_is_never_delivered(bit: int) -> None:
    damaged = bytearray(GOOD)
    damaged[bit // 8] ^= 1 << (bit % 8)
    decoder = _decoder()
    assert decoder.feed(bytes(damaged)) == []
    assert decoder.stats.bad_crc + decoder.stats.bad_cobs >= 1
    assert decoder.feed(GOOD) == [message_content(KEY, PAYLOAD)]


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=10), st.data())
def test_any_split_of_a_stream_delivers_every_frame(
    payloads: list[bytes], data: st.DataObject
) -> None:
    stream = b"".join(frame(message_content(KEY, p)) for p in payloads)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    decoder, out = _decoder(), []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        out += decoder.feed(stream[a:b])
    assert [parse_content(c).payload for c in out] == payloads  # type: ignore[union-attr]


def test_oversize_runs_are_discarded() -> None:
    decoder = FrameDecoder(100)
    assert decoder.feed(b"\x01" * 500) == []
    assert decoder.feed(b"\x01" * 50 + GOOD) == [message_content(KEY, PAYLOAD)]
    assert decoder.stats.oversize == 1


def test_content_layouts() -> None:
    parsed = parse_content(message_content(KEY, PAYLOAD))
    assert isinstance(parsed, MessageFrame) and str(parsed.key) == KEY and parsed.payload == PAYLOAD
    beat = parse_content(liveliness_content(alive("rm501", "vision"), True))
    assert beat == LivelinessFrame("workcell/rm501/alive/vision", True)
    for bad, match in [
        (b"\x09\x01\x01\x01", "unknown frame type"),
        (b"\x01\x63\x01\x01\x01a", "unknown party"),
        (b"\x01\x01\x01\xee\x01a", "unknown code"),
        (b"\x01\x01\x01\x01\x09a", "cell name length"),
    ]:
        with pytest.raises(DecodeError, match=match):
            parse_content(bad)
    with pytest.raises(ValueError, match="workcell message keys only"):
        message_content("some/other/key", b"")


def test_serial_urls() -> None:
    t = open_transport("serial:///dev/ttyS9?baud=9600")
    assert isinstance(t, SerialTransport) and t.port == "/dev/ttyS9" and t.baud == 9600
    with pytest.raises(ValueError, match="baud must be an integer"):
        open_transport("serial:///dev/null?baud=fast")


async def test_messages_both_directions_over_ptys_with_noise(pty_cable: PtyCable) -> None:
    async with SerialTransport(pty_cable.a_path) as a, SerialTransport(pty_cable.b_path) as b:
        planner, controller = Bus(a, party="planner"), Bus(b, party="controller")
        async with (
            controller.subscribe(Code.STOP) as c_in,
            planner.subscribe(Code.ALL_CLEAR, sender="controller") as p_in,
        ):
            await planner.send("controller", Stop("one"))
            async with asyncio.timeout(TIMEOUT_S):
                assert (await anext(c_in)).message == Stop("one")
            pty_cable.inject_to_b(
                b"\x13\x37\x00\xde\xad\xbe\xef" + GOOD[1:20]
            )  # noise and a torn frame
            await planner.send("controller", Stop("two"))
            await controller.send("planner", AllClear(3.0))
            async with asyncio.timeout(TIMEOUT_S):
                assert (await anext(c_in)).message == Stop("two")
                assert (await anext(p_in)).message == AllClear(3.0)
        assert b.stats.rejected >= 2 and b.decoder.stats.bad_crc + b.decoder.stats.bad_cobs >= 2


async def test_transfer_over_ptys_in_small_chunks(pty_cable: PtyCable) -> None:
    locus = Locus(
        9, tuple(LocusMove((float(i - 150), 10.0, 170.0), MoveFlags(i % 4)) for i in range(300))
    )
    async with SerialTransport(pty_cable.a_path) as a, SerialTransport(pty_cable.b_path) as b:
        planner, controller = Bus(a, party="planner"), Bus(b, party="controller")
        rx = TransferReceiver(CONTENT_TRAJECTORY)
        async with controller.subscribe(
            Code.START_OF_FILE, Code.TRAJECTORY, Code.END_OF_FILE, maxsize=1024
        ) as inbox:
            await planner.send_transfer("controller", CONTENT_TRAJECTORY, encode_locus(locus))
            body = None
            async with asyncio.timeout(TIMEOUT_S):
                while body is None:
                    body = rx.offer((await anext(inbox)).message)
        assert decode_locus(body) == locus
        assert a.chunk_bytes == 1024 and rx.stats.dropped == 0


async def test_heartbeat_liveliness_over_ptys(pty_cable: PtyCable) -> None:
    async with (
        SerialTransport(pty_cable.a_path, heartbeat_s=0.05) as a,
        SerialTransport(pty_cable.b_path, heartbeat_s=0.05) as b,
    ):
        vision, controller = Bus(a, party="vision"), Bus(b, party="controller")
        async with controller.watch_alive("vision") as states:
            async with vision.announce():
                async with asyncio.timeout(TIMEOUT_S):
                    assert await anext(states) is True
            async with asyncio.timeout(TIMEOUT_S):  # goodbye frame
                assert await anext(states) is False
            async with vision.announce():
                async with asyncio.timeout(TIMEOUT_S):
                    assert await anext(states) is True
                await a.close()  # the line goes dead without a goodbye: heartbeats stop
                async with asyncio.timeout(TIMEOUT_S):
                    assert await anext(states) is False


async def test_robot_entering_round_trip_over_pty(pty_cable: PtyCable) -> None:
    async with SerialTransport(pty_cable.a_path) as a, SerialTransport(pty_cable.b_path) as b:
        async with Bus(b, party="vision").subscribe() as inbox:
            await Bus(a, party="controller").send("vision", RobotEntering((30.0, 10.0, 150.0)))
            async with asyncio.timeout(TIMEOUT_S):
                got = await anext(inbox)
        assert (
            got.message == RobotEntering((30.0, 10.0, 150.0))
            and got.key.code is Code.ROBOT_ENTERING
        )


async def test_line_noise_inside_a_transfer_drops_it_and_the_next_one_applies(
    pty_cable: PtyCable,
) -> None:
    def wire(msgs: list[Message], damage_frame: int | None = None) -> bytes:
        frames = []
        for i, msg in enumerate(msgs):
            raw = bytearray(
                frame(
                    message_content(
                        f"workcell/rm501/planner/controller/{msg.code.value}", encode(msg)
                    )
                )
            )
            if i == damage_frame:
                raw[len(raw) // 2] ^= 0x10  # one bit of line noise mid-frame
            frames.append(bytes(raw))
        return b"".join(frames)

    sender = TransferSender()
    old, hit, new = (
        encode_locus(Locus(n, (LocusMove((float(n), 0.0, 180.0)),) * 40)) for n in (1, 2, 3)
    )
    async with SerialTransport(pty_cable.b_path) as b:
        controller = Bus(b, party="controller")
        rx = TransferReceiver(CONTENT_TRAJECTORY)
        codes = (Code.START_OF_FILE, Code.TRAJECTORY, Code.END_OF_FILE)
        applied: list[bytes] = []
        async with controller.subscribe(*codes, maxsize=1024) as inbox:

            async def apply_until_eof() -> None:
                while True:
                    envelope = await anext(inbox)
                    body = rx.offer(envelope.message)
                    if body is not None:
                        applied.append(body)
                    if envelope.key.code is Code.END_OF_FILE:
                        return

            for body, damage in ((old, None), (hit, 2), (new, None)):
                pty_cable.inject_to_b(wire(sender.messages(CONTENT_TRAJECTORY, body, 64), damage))
                async with asyncio.timeout(TIMEOUT_S):
                    await apply_until_eof()
                if body is hit:
                    assert applied == [old]  # the damaged transfer changed nothing
        assert applied == [old, new]
        assert rx.stats.dropped == 1 and b.decoder.stats.bad_crc + b.decoder.stats.bad_cobs == 1
