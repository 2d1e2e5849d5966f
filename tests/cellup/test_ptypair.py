"""The pty cable relays both ways, byte-exact, and its tap sees what crossed."""

from __future__ import annotations

import asyncio

from protocol.codec import encode
from protocol.codes import Code
from protocol.keys import key
from protocol.messages import Stop
from protocol.transport.serial import LineMonitor, SerialTransport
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
    monitor = LineMonitor()
    seen: dict[str, list[str]] = {"a>b": [], "b>a": []}
    for way, data in tapped:  # the reliable channel's pieces, reassembled as the ends do
        seen[way] += [str(m.key) for m in monitor.feed(way, data)]
    assert seen == {"a>b": [k1], "b>a": [k2]}
    assert cable.bytes_relayed > 0
