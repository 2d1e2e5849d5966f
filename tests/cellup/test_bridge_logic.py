"""Bridge logic between two in-memory hubs (network and line): what crosses, what is refused."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest

from protocol.codec import encode
from protocol.codes import Code
from protocol.keys import key
from protocol.messages import G64Reply, MoveFlags, Stop, ViaPoint
from protocol.transport.base import Sample, Transport
from protocol.transport.memory import MemoryTransport
from services.cellup.bridge import Bridge
from tests.waiting import wait_until

CELL = "rm501"


async def first(samples: AsyncIterator[Sample], timeout_s: float = 2.0) -> Sample:
    async with asyncio.timeout(timeout_s):
        return await anext(samples)


@pytest.fixture
async def sides(
    request: pytest.FixtureRequest,
) -> AsyncIterator[tuple[Transport, Transport, Transport, Transport]]:
    """(bridge's network side, a network peer, bridge's line side, the far end of the line)."""
    name = request.node.name
    transports = [
        MemoryTransport(f"net-{name}"),
        MemoryTransport(f"net-{name}"),
        MemoryTransport(f"line-{name}"),
        MemoryTransport(f"line-{name}"),
    ]
    for t in transports:
        await t.open()
    yield transports[0], transports[1], transports[2], transports[3]
    for t in transports:
        await t.close()


async def test_both_directions_and_refusals(
    sides: tuple[Transport, Transport, Transport, Transport],
) -> None:
    net, peer, line, far = sides
    bridge = Bridge(net, line, cell=CELL, party="planner")
    via = encode(ViaPoint(3, 1, MoveFlags.VITAL, (1.0, 2.0, 3.0), 9.0))
    async with asyncio.TaskGroup() as tg:
        down = tg.create_task(bridge.run_down())
        up = tg.create_task(bridge.run_up())

        async def bridge_subscribed() -> bool:
            down_key = key(CELL, "controller", "planner", Code.VIA_POINT)
            up_key = key(CELL, "planner", "controller", Code.STOP)
            return await peer.matched(down_key) and await far.matched(up_key)

        await wait_until(bridge_subscribed)
        async with (
            far.subscribe("workcell/rm501/*/planner/*") as at_far,
            peer.subscribe("workcell/*/*/controller/*") as at_peer,
        ):
            # network → line: addressed to the planner
            await peer.publish(key(CELL, "controller", "planner", Code.VIA_POINT), via)
            got = await first(at_far)
            assert (
                got.key == key(CELL, "controller", "planner", Code.VIA_POINT) and got.payload == via
            )
            # line → network: from the planner, checked and forwarded unchanged
            stop = encode(Stop("operator"))
            await far.publish(key(CELL, "planner", "controller", Code.STOP), stop)
            assert (await first(at_peer)).payload == stop
            # refused: spoofed sender, garbage payload, wrong cell, addressed to itself
            await far.publish(key(CELL, "vision", "controller", Code.STOP), stop)
            await far.publish(key(CELL, "planner", "controller", Code.STOP), b"\xc1garbage")
            await far.publish(key("other", "planner", "controller", Code.STOP), stop)
            await far.publish(key(CELL, "planner", "planner", Code.STOP), stop)
            await far.publish(
                key(CELL, "planner", "controller", Code.STATE), stop
            )  # payload is not a STATE
            # a good message last: once it is through, the bridge has judged all before it
            await far.publish(key(CELL, "planner", "controller", Code.STOP), stop)
            assert (await first(at_peer)).payload == stop
            assert bridge.up.sent == 2
            # (the memory hub echoes the bridge's own down-going via-point: one more "wrong sender")
            assert (
                bridge.up.reasons["undecodable"] == 2
            )  # garbage, and a STOP payload on a STATE key
            assert bridge.up.reasons["wrong cell"] == 1 and bridge.up.reasons["loop"] == 1
            assert bridge.up.reasons["wrong sender"] >= 1
            assert at_peer.qsize() == 0  # type: ignore[attr-defined]
        down.cancel()
        up.cancel()


async def test_message_filter_sends_only_the_chosen_codes_down(
    sides: tuple[Transport, Transport, Transport, Transport],
) -> None:
    net, peer, line, far = sides
    bridge = Bridge(net, line, cell=CELL, party="controller", down_codes=[Code.G64_REPLY])
    async with asyncio.TaskGroup() as tg:
        down = tg.create_task(bridge.run_down())
        await wait_until(lambda: peer.matched(key(CELL, "planner", "controller", Code.STOP)))
        async with far.subscribe("workcell/**") as at_far:
            await peer.publish(key(CELL, "planner", "controller", Code.STOP), encode(Stop("x")))
            reply = encode(G64Reply(7, b"\x01\x02"))
            await peer.publish(key(CELL, "sim", "controller", Code.G64_REPLY), reply)
            got = await first(at_far)
            assert got.payload == reply
            assert bridge.down.received == 2 and bridge.down.sent == 1
        down.cancel()


def test_unknown_party_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown party"):
        Bridge(MemoryTransport("a"), MemoryTransport("b"), cell=CELL, party="nobody")
