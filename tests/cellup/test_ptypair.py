"""The pty cable relays both ways, byte-exact, and its tap sees what crossed."""

from __future__ import annotations

import asyncio

from protocol.codec import encode
from protocol.codes import Code
from protocol.keys import key
from protocol.messages import Stop
from protocol.transport.framing import FrameDecoder, MessageFrame, parse_content
from protocol.transport.serial import MAX_FRAME_BYTES, SerialTransport
from services.cellup.ptypair import PtyPair


async def test_cable_relays_both_ways_and_the_tap_decodes_the_frames() -> None:
    tapped: list[tuple[str, bytes]] = []
    async with PtyPair("test", lambda way, data: tapped.append((way, data))) as cable:
        a, b = SerialTransport(cable.a_path), SerialTransport(cable.b_path)
        async with a, b, a.subscribe("workcell/**") as at_a, b.subscribe("workcell/**") as at_b:
            k1 = key("rm501", "planner", "controller", Code.STOP)
            k2 = key("rm501", "controller", "planner", Code.STOP)
            await a.publish(k1, encode(Stop("one")))
            await b.publish(k2, encode(Stop("two")))
            async with asyncio.timeout(5):
                got_b, got_a = await anext(at_b), await anext(at_a)
    assert (got_b.key, got_b.payload) == (k1, encode(Stop("one")))
    assert (got_a.key, got_a.payload) == (k2, encode(Stop("two")))
    seen = {}
    for way in ("a>b", "b>a"):
        decoder = FrameDecoder(MAX_FRAME_BYTES)
        frames = [
            parse_content(c) for c in decoder.feed(b"".join(d for w, d in tapped if w == way))
        ]
        seen[way] = [str(f.key) for f in frames if isinstance(f, MessageFrame)]
    assert seen == {"a>b": [k1], "b>a": [k2]}
    assert cable.bytes_relayed > 0
