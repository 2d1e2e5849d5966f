"""The pty cable relays both ways, byte-exact, and its tap sees what crossed."""

from __future__ import annotations

import asyncio
import contextlib
import os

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


async def _through(cable: PtyPair, payload: bytes) -> bytes:
    """`payload` written into end a, as read at end b (raw tty devices, as pyserial opens them)."""
    a = os.open(cable.a_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    b = os.open(cable.b_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    got = bytearray()
    arrived = asyncio.Event()

    def readable() -> None:
        with contextlib.suppress(BlockingIOError):
            got.extend(os.read(b, 65536))
        arrived.set()

    loop = asyncio.get_running_loop()
    loop.add_reader(b, readable)
    try:
        for i in range(0, len(payload), 256):  # in pieces a pty buffer takes, each relayed
            os.write(a, payload[i : i + 256])  # before the next is written
            async with asyncio.timeout(5):
                while len(got) < min(i + 256, len(payload)):
                    arrived.clear()
                    await arrived.wait()
    finally:
        loop.remove_reader(b)
        os.close(a)
        os.close(b)
    return bytes(got)


async def test_bit_errors_corrupt_the_line_while_set_and_only_then() -> None:
    """`bit_error_rate` flips bits in what crosses (the soak's serial-noise fault); 0 is exact."""
    payload = bytes(range(256)) * 8
    async with PtyPair("noisy", seed=3) as cable:
        for rate, exact in ((0.01, False), (0.0, True)):
            cable.bit_error_rate = rate
            before = cable.bits_flipped
            got = await _through(cable, payload)
            assert len(got) == len(payload)  # a flip changes a byte, never the length
            assert (got == payload) is exact
            assert (cable.bits_flipped > before) is not exact
            wrong = sum(x != y for x, y in zip(got, payload, strict=True))
            assert wrong <= cable.bits_flipped - before
