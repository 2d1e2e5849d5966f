"""Serial links that recover: the ARQ logic, compact G64 frames, and real pty lines with noise."""

from __future__ import annotations

import asyncio
import os

import pytest
import serial

from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.scene import load_scene
from protocol.bus import Bus
from protocol.codec import decode, encode
from protocol.codes import Code
from protocol.errors import DecodeError
from protocol.g64.arm import READ_CYCLE
from protocol.g64.registers import DAC_ADDRESSES
from protocol.keys import key
from protocol.messages import CONTENT_BLOCKED, G64Reply, G64Request, State, Stop
from protocol.transfer import TransferReceiver, encode_blocked
from protocol.transport import open_transport
from protocol.transport.arq import SEQ_MODULUS, ArqReceiver, ArqSender
from protocol.transport.channel import Channel
from protocol.transport.framing import (
    FrameDecoder,
    MessageFrame,
    SyncFrame,
    ack_content,
    crc16,
    data_content,
    frame,
    g64_content,
    liveliness_content,
    message_content,
    parse_content,
    sync_content,
)
from protocol.transport.serial import SerialTransport
from services.cellup.ptypair import PtyPair
from tests.waiting import wait_until

TIMEOUT_S = 20.0
STOP_KEY = key("rm501", "planner", "controller", Code.STOP)
G64_KEY = key("rm501", "controller", "sim", Code.G64_REQUEST)
SERVO_CYCLE = G64Request(
    7, ((0xAF404, 0x90), (0xAF406, 0x80), (0xAF504, 0x7F)), (0xAF400, 0xAF401, 0xAF402)
)


# ------------------------------------------------------------------ ARQ logic (no line)


def _deliver_all(sender: ArqSender, receiver: ArqReceiver, lose: set[int]) -> list[bytes]:
    """Pump pieces through, losing the transmissions whose order number is in `lose`."""
    out: list[bytes] = []
    now, sent = 0.0, 0
    while not sender.idle:
        now += 0.01
        piece = sender.next_piece(now)
        if piece is None:
            now += sender.retransmit_s
            continue
        sender.sent(piece, now)
        sent += 1
        if sent in lose:
            continue
        out += receiver.accept(piece.seq, piece.last, piece.data) or []
        sender.on_ack(*receiver.ack(), now)
    return out


def test_selective_repeat_resends_only_what_was_lost_and_keeps_order() -> None:
    sender, receiver = ArqSender(piece_bytes=8), ArqReceiver(1 << 20)
    contents = [bytes([i]) * (5 + 7 * i) for i in range(1, 12)]
    for c in contents:
        sender.push(c)
    pieces = sum(-(-len(c) // 8) for c in contents)
    assert _deliver_all(sender, receiver, lose={3, 4, 9, 30}) == contents
    assert sender.stats.retransmitted == 4 and sender.stats.pieces_sent == pieces + 4
    assert receiver.stats.out_of_order > 0 and sender.pending_bytes == 0


def test_sequence_numbers_wrap_around() -> None:
    sender, receiver = ArqSender(piece_bytes=1), ArqReceiver(1 << 20)
    contents = [os.urandom(1) * 3 for _ in range(SEQ_MODULUS // 3 + 40)]
    for c in contents:
        sender.push(c)
    assert _deliver_all(sender, receiver, lose={SEQ_MODULUS - 2, SEQ_MODULUS + 5}) == contents


def test_a_repeated_piece_is_delivered_once() -> None:
    sender, receiver = ArqSender(piece_bytes=4), ArqReceiver(1 << 20)
    sender.push(b"abcdefgh")
    first = sender.next_piece(0.0)
    assert first is not None
    sender.sent(first, 0.0)
    second = sender.next_piece(0.0)
    assert second is not None
    assert receiver.accept(first.seq, first.last, first.data) == []
    assert receiver.accept(second.seq, second.last, second.data) == [b"abcdefgh"]
    assert receiver.accept(second.seq, second.last, second.data) is None  # its ACK was lost
    assert receiver.ack() == (2, 0) and receiver.stats.duplicates == 1


def test_reset_sends_every_unfinished_content_whole_from_zero() -> None:
    sender = ArqSender(piece_bytes=4)
    for c in (b"done", b"half-acked", b"queued"):
        sender.push(c)
    for _ in range(3):  # "done" and 2 of "half-acked"'s 3 pieces
        piece = sender.next_piece(0.0)
        assert piece is not None
        sender.sent(piece, 0.0)
    assert sender.on_ack(2, 0, 0.0)  # "done" and the first piece of "half-acked" arrived
    sender.reset()  # the far end restarted: it has nothing whole of "half-acked"
    receiver = ArqReceiver(1 << 20)
    assert _deliver_all(sender, receiver, lose=set()) == [b"half-acked", b"queued"]


def test_stale_acks_and_oversize_contents_are_refused() -> None:
    sender = ArqSender(piece_bytes=4)
    assert not sender.on_ack(5, 0, 0.0)  # nothing in flight
    sender.push(b"12345678")
    piece = sender.next_piece(0.0)
    assert piece is not None and not sender.on_ack(40, 0, 0.0)  # beyond what was sent
    receiver = ArqReceiver(max_content_bytes=6)
    assert receiver.accept(0, False, b"1234") == [] and receiver.accept(1, True, b"5678") == []
    assert receiver.accept(2, True, b"ok") == [b"ok"] and receiver.stats.oversize == 1


# ------------------------------------------------------------------ compact G64 frames

# A servo cycle's request: type, parties (controller 3 → sim 4), cell, req_id, 3 writes, 3 reads.
GOLDEN_G64_REQUEST = bytes.fromhex(
    "03030405726d35303100000007030af404900af406800af5047f030af4000af4010af402"
)


def test_compact_g64_frames_golden_and_round_trip() -> None:
    content = g64_content(G64_KEY, encode(SERVO_CYCLE))
    assert content == GOLDEN_G64_REQUEST
    parsed = parse_content(content)
    assert isinstance(parsed, MessageFrame) and str(parsed.key) == G64_KEY
    assert parsed.payload == encode(SERVO_CYCLE)
    reply_key = key("rm501", "sim", "controller", Code.G64_REPLY)
    for reply in (G64Reply(7, data=b"\x1f\x40\x05"), G64Reply(8, error="0xaf405 not readable")):
        compact = g64_content(reply_key, encode(reply))
        assert compact is not None and compact[0] == 0x04
        back = parse_content(compact)
        assert isinstance(back, MessageFrame) and back.payload == encode(reply)
    full_cycle = G64Request(1, SERVO_CYCLE.writes, tuple(range(0xAF400, 0xAF407)))
    wire = len(frame(g64_content(G64_KEY, encode(full_cycle)) or b""))
    assert wire < len(frame(message_content(G64_KEY, encode(full_cycle)))) / 2


def test_link_frames_golden_as_in_protocol_md() -> None:
    servo = G64Request(1, tuple((a, 0x80) for a in DAC_ADDRESSES), READ_CYCLE)
    reply = G64Reply(1, data=bytes.fromhex("1f40000a3e8005"))
    reply_key = key("rm501", "sim", "controller", Code.G64_REPLY)
    assert frame(g64_content(G64_KEY, encode(servo)) or b"").hex(" ") == (
        "00 0a 03 03 04 05 72 6d 35 30 31 01 01 12 01 03 0a f4 04 80 0a f4 06 80 0a f5 04 80 "
        "08 0a f4 0c 0a f4 01 0a f4 02 0a f4 03 0a f5 0c 0a f5 01 0a f4 08 0a f4 09 05 fa 00"
    )
    assert frame(g64_content(reply_key, encode(reply)) or b"").hex(" ") == (
        "00 0a 04 04 03 05 72 6d 35 30 31 01 01 02 01 04 07 1f 40 07 0a 3e 80 05 37 d9 00"
    )
    stop = message_content(STOP_KEY, encode(Stop("collision")))
    assert frame(data_content(0, 5, True, stop)).hex(" ").startswith("00 02 05 01 2c 05 01 26 01")
    assert frame(ack_content(0, 6, 0b101)).hex(" ") == "00 02 06 01 02 06 01 01 04 05 2c d5 00"
    assert frame(sync_content(0x1234ABCD)).hex(" ") == "00 08 07 12 34 ab cd 50 17 00"
    assert frame(sync_content(0x1234ABCD, ack=True)).hex(" ") == "00 08 08 12 34 ab cd 35 ee 00"


def test_g64_messages_the_compact_frame_cannot_carry_go_as_messages() -> None:
    assert g64_content(G64_KEY, encode(G64Request(1, (), (1 << 24,)))) is None
    assert g64_content(G64_KEY, encode(G64Request(1 << 32))) is None
    assert g64_content(G64_KEY, b"not msgpack") is None
    assert g64_content(STOP_KEY, encode(Stop("x"))) is None


@pytest.mark.parametrize(
    "content",
    [
        data_content(1, 7, False, b"\x01\x02piece"),
        ack_content(0, 513, 0xF0F0F0F0),
        sync_content(0xC0FFEE, ack=True),
        g64_content(key("rm501", "sim", "controller", Code.G64_REPLY), encode(G64Reply(3, b"ab"))),
        g64_content(G64_KEY, encode(SERVO_CYCLE)),
        liveliness_content("workcell/rm501/alive/vision", True),
        message_content(STOP_KEY, encode(Stop("collision"))),
    ],
)
def test_a_flipped_closing_delimiter_is_never_taken_for_a_frame(content: bytes | None) -> None:
    """00 → 01 at a frame's end adds a byte the CRC cannot see; the layouts must refuse it."""
    assert content is not None
    damaged = bytearray(frame(content))
    damaged[-1] = 0x01
    longer = FrameDecoder(4096).feed(bytes(damaged) + frame(content))
    assert longer[0] == content + crc16(content).to_bytes(2, "big")[:1]  # passed the CRC
    with pytest.raises(DecodeError):
        parsed = parse_content(longer[0])
        assert isinstance(parsed, MessageFrame)
        decode(parsed.payload, expected=parsed.key.code)
    assert longer[1:] == [content]


def test_serial_url_parameters() -> None:
    t = open_transport("serial:///dev/ttyS9?baud=460800&arq=0&g64_deadline_ms=5")
    assert isinstance(t, SerialTransport)
    assert (t.baud, t.arq, t.g64_deadline_s) == (460800, False, 0.005)
    with pytest.raises(ValueError, match="arq must be 0 or 1"):
        open_transport("serial:///dev/ttyS9?arq=2")


# ------------------------------------------------------------------ real pty lines


def _scene_bodies() -> list[bytes]:
    grid = JointGrid(5.0)
    return [
        encode_blocked(5.0, blocked_units(list(load_scene(f"scenes/{name}").obstacles), grid))
        for name in ("two_obstacles.toml", "fig4_5_upright_cylinder.toml", "unknown_height.toml")
    ]


async def test_blocked_transfers_arrive_intact_over_a_line_with_bit_errors() -> None:
    bodies = _scene_bodies() * 2
    async with PtyPair("noisy", bit_error_rate=1e-3, seed=11) as cable:
        async with SerialTransport(cable.a_path) as a, SerialTransport(cable.b_path) as b:
            vision, planner = Bus(a, party="vision"), Bus(b, party="planner")
            rx = TransferReceiver(CONTENT_BLOCKED)
            codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE)
            applied: list[bytes] = []
            async with planner.subscribe(*codes, maxsize=4096) as inbox:
                for body in bodies:
                    await vision.send_transfer("planner", CONTENT_BLOCKED, body, chunk_bytes=64)
                    got = None
                    async with asyncio.timeout(TIMEOUT_S):
                        while got is None:
                            got = rx.offer((await anext(inbox)).message)
                    applied.append(got)
    assert applied == bodies and rx.stats.dropped == 0
    assert cable.bits_flipped > 0 and a.link.stats.retransmitted > 0  # errors were made, repaired
    assert b.decoder.stats.bad_crc + b.decoder.stats.bad_cobs > 0


async def test_no_corrupted_message_is_ever_delivered_and_reliable_ones_all_arrive() -> None:
    stops = [Stop(f"reason {i} " + "x" * (i % 90)) for i in range(120)]
    states = [
        State(float(i), (1.0, 2.0, 3.0), (0.0, 0.0, 180.0), (1, 2, 3), "idle", 0, i)
        for i in range(len(stops))
    ]
    state_key = key("rm501", "planner", "controller", Code.STATE)
    async with PtyPair("noisy", bit_error_rate=1e-3, seed=5) as cable:
        async with SerialTransport(cable.a_path) as a, SerialTransport(cable.b_path) as b:
            planner = Bus(a, party="planner")
            got: list[Stop] = []
            heard: list[bytes] = []
            async with b.subscribe(
                key("rm501", "planner", "controller", "*"), maxsize=1024
            ) as inbox:
                for stop, state in zip(stops, states, strict=True):
                    await planner.send("controller", stop)
                    await a.publish(state_key, encode(state))  # sent once, unacknowledged
                async with asyncio.timeout(TIMEOUT_S):
                    while len(got) < len(stops):
                        sample = await anext(inbox)
                        if sample.key == state_key:
                            heard.append(sample.payload)
                        else:
                            got.append(Stop(**_fields(sample.payload)))
    assert got == stops  # every one, once, in order, intact
    assert set(heard) <= {encode(s) for s in states}  # telemetry may be lost, never corrupt
    assert b.decoder.stats.bad_crc + b.decoder.stats.bad_cobs > 0


def _fields(payload: bytes) -> dict[str, str]:
    msg = decode(payload, expected=Code.STOP)
    assert isinstance(msg, Stop)
    return {"reason": msg.reason}


async def test_a_repeated_data_frame_after_a_lost_ack_is_delivered_once() -> None:
    """The far end is driven by hand (raw frames on a real pty) and repeats a piece."""
    async with PtyPair("hand") as cable, SerialTransport(cable.b_path) as b:
        raw = await asyncio.to_thread(serial.Serial, cable.a_path, 115200, timeout=0.05)
        decoder = FrameDecoder(4096)
        try:
            async with b.subscribe("workcell/**") as inbox:
                assert isinstance(inbox, Channel)
                await asyncio.to_thread(raw.write, frame(sync_content(0xFEED)))
                async with asyncio.timeout(TIMEOUT_S):
                    while not b.link.synced:  # answer b's SYNC as the far end would
                        for content in decoder.feed(await asyncio.to_thread(raw.read, 256)):
                            sync = parse_content(content)
                            if isinstance(sync, SyncFrame) and not sync.ack:
                                ack = frame(sync_content(sync.epoch, ack=True))
                                await asyncio.to_thread(raw.write, ack)
                piece = data_content(0, 0, True, message_content(STOP_KEY, encode(Stop("once"))))
                await asyncio.to_thread(raw.write, frame(piece) + frame(piece))  # ACK "lost"
                async with asyncio.timeout(TIMEOUT_S):
                    first = await anext(inbox)
                await wait_until(lambda: b.link.stats.duplicates > 0, TIMEOUT_S)
                assert first.payload == encode(Stop("once")) and inbox.qsize() == 0
        finally:
            await asyncio.to_thread(raw.close)
    assert b.link.stats.duplicates == 1


async def test_a_g64_request_past_its_deadline_is_dropped_not_sent_late() -> None:
    """At 300 baud a 40-byte STOP holds the (modelled) line for 1.3 s: a G64 cycle asked
    for meanwhile cannot start within its 40 ms deadline, so it never goes; the link carries on."""
    async with PtyPair("slow") as cable:
        async with SerialTransport(cable.a_path, 300) as a, SerialTransport(cable.b_path, 300) as b:
            controller = Bus(a, party="controller")
            async with b.subscribe("workcell/**", maxsize=64) as inbox:
                await controller.send("planner", Stop("first"))
                async with asyncio.timeout(TIMEOUT_S):
                    assert (await anext(inbox)).payload == encode(Stop("first"))
                await controller.send("sim", SERVO_CYCLE)  # the line is still busy with "first"
                await controller.send("planner", Stop("after"))
                async with asyncio.timeout(TIMEOUT_S):
                    after = await anext(inbox)
    assert after.payload == encode(Stop("after"))  # the G64 frame would have come first
    assert a.link.stats.late_dropped == 1 and a.stats.reasons["g64-late"] == 1


async def test_real_time_traffic_overtakes_a_bulk_transfer() -> None:
    body = os.urandom(6000)  # ≈ 0.6 s at 115,200 baud
    async with PtyPair("busy", line_baud=115_200) as cable:
        async with SerialTransport(cable.a_path) as a, SerialTransport(cable.b_path) as b:
            vision = Bus(a, party="vision")
            async with b.subscribe("workcell/**", maxsize=4096) as inbox:
                await vision.send_transfer("planner", CONTENT_BLOCKED, body)
                await vision.send("planner", Stop("now"))
                await a.publish(
                    key("rm501", "vision", "sim", Code.G64_REQUEST), encode(SERVO_CYCLE)
                )
                order: list[str] = []
                async with asyncio.timeout(TIMEOUT_S):
                    while not order or order[-1] != Code.END_OF_FILE.value:
                        order.append((await anext(inbox)).key.rpartition("/")[2])
    # queued after the whole transfer, delivered before its first chunk
    assert order.index(Code.STOP.value) < order.index(Code.BLOCKED.value)
    assert order.index(Code.G64_REQUEST.value) < order.index(Code.BLOCKED.value)


async def test_an_end_that_restarts_resynchronises() -> None:
    to_controller = key("rm501", "planner", "controller", Code.STOP)
    to_planner = key("rm501", "controller", "planner", Code.STOP)
    async with PtyPair("restart") as cable, SerialTransport(cable.b_path) as b:
        async with b.subscribe(to_planner) as at_b:
            a = SerialTransport(cable.a_path)
            async with a, a.subscribe(to_controller) as at_a:
                await b.publish(to_controller, encode(Stop("1")))
                await a.publish(to_planner, encode(Stop("x")))
                async with asyncio.timeout(TIMEOUT_S):
                    assert (await anext(at_a)).payload == encode(Stop("1"))
                    assert (await anext(at_b)).payload == encode(Stop("x"))
                # "1" acknowledged before the far end goes (a loaded host may close it
                # first: then "1" is rightly re-sent to the new end, unacknowledged)
                await wait_until(lambda: all(s.idle for s in b.link.senders), TIMEOUT_S)
            await b.publish(to_controller, encode(Stop("2")))  # while the far end is down
            a_again = SerialTransport(cable.a_path)  # a new process: a new epoch, numbering from 0
            async with a_again, a_again.subscribe(to_controller) as at_a:
                await a_again.publish(to_planner, encode(Stop("y")))
                async with asyncio.timeout(TIMEOUT_S):
                    assert (await anext(at_a)).payload == encode(Stop("2"))
                    assert (await anext(at_b)).payload == encode(Stop("y"))
    assert b.link.stats.resets == 1


async def test_arq_off_speaks_the_plain_frames_of_before() -> None:
    tapped: list[tuple[str, bytes]] = []
    async with PtyPair("plain", lambda way, data: tapped.append((way, data))) as cable:
        a = SerialTransport(cable.a_path, arq=False)
        b = SerialTransport(cable.b_path, arq=False)
        async with a, b, b.subscribe("workcell/**") as inbox:
            await a.publish(STOP_KEY, encode(Stop("plain")))
            await a.publish(G64_KEY, encode(SERVO_CYCLE))
            async with asyncio.timeout(TIMEOUT_S):
                got = [(await anext(inbox)).payload for _ in range(2)]
    assert got == [encode(SERVO_CYCLE), encode(Stop("plain"))]  # G64 first: its priority
    decoder = FrameDecoder(4096)
    kinds = {c[0] for c in decoder.feed(b"".join(d for way, d in tapped if way == "a>b"))}
    assert kinds == {0x01}  # MESSAGE frames only: no SYNC, DATA or compact G64
