"""The in-memory transport and the Bus on it: routing, links, drops, bad input, liveliness."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import numpy as np
import pytest

from protocol.bus import Bus, Envelope
from protocol.codec import MAX_PAYLOAD_BYTES, encode
from protocol.codes import Code
from protocol.messages import CONTENT_BLOCKED, AllClear, EnvironmentChanged, Stop
from protocol.transfer import TransferReceiver, decode_blocked, encode_blocked
from protocol.transport import open_transport
from protocol.transport.keyexpr import matches
from protocol.transport.memory import MemoryTransport
from tests.waiting import wait_until

TIMEOUT_S = 2.0


async def _next(it: AsyncIterator[Envelope]) -> Envelope:
    async with asyncio.timeout(TIMEOUT_S):
        return await anext(it)


@pytest.mark.parametrize(
    ("pattern", "key", "expected"),
    [
        ("workcell/**", "workcell/rm501/vision/planner/blocked", True),
        ("workcell/rm501/*/planner/*", "workcell/rm501/vision/planner/blocked", True),
        ("workcell/rm501/*/planner/*", "workcell/rm501/vision/controller/blocked", False),
        ("workcell/**/blocked", "workcell/rm501/vision/planner/blocked", True),
        ("workcell/rm501/**", "workcell/rm501", True),
        ("workcell/*", "workcell/rm501/x", False),
    ],
)
def test_keyexpr_matching(pattern: str, key: str, expected: bool) -> None:
    assert matches(pattern, key) is expected


def test_open_transport_urls() -> None:
    assert isinstance(open_transport("memory://a"), MemoryTransport)
    with pytest.raises(ValueError, match="unknown transport URL"):
        open_transport("carrier-pigeon://x")
    with pytest.raises(ValueError, match="unknown zenoh parameter"):
        open_transport("zenoh:?colour=red")


async def test_send_reaches_only_the_addressed_party() -> None:
    async with MemoryTransport("route") as t:
        vision, planner, controller = (Bus(t, party=p) for p in ("vision", "planner", "controller"))
        async with (
            planner.subscribe(Code.ENVIRONMENT_CHANGED) as p_in,
            controller.subscribe() as c_in,
        ):
            await vision.send("planner", EnvironmentChanged(1, "appeared", 10.0))
            await vision.send("controller", AllClear(11.0))
            got = await _next(p_in)
            assert got.message == EnvironmentChanged(1, "appeared", 10.0)
            assert (got.key.sender, got.key.recipient) == ("vision", "planner")
            assert (await _next(c_in)).message == AllClear(11.0)
            # sent last: when they are in, anything misrouted before them would be in too
            await vision.send("planner", EnvironmentChanged(2, "last", 12.0))
            await vision.send("controller", AllClear(12.0))
            assert (await _next(p_in)).message == EnvironmentChanged(2, "last", 12.0)
            assert (await _next(c_in)).message == AllClear(12.0)
            assert planner.stats.received == 2 and controller.stats.received == 2


async def test_transfer_over_the_bus() -> None:
    blocked = np.zeros((61, 29, 19), dtype=bool)
    blocked[20:30, 3:9, 2:7] = True
    async with MemoryTransport("xfer") as t:
        vision, planner = Bus(t, party="vision"), Bus(t, party="planner")
        rx = TransferReceiver(CONTENT_BLOCKED)
        codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE)
        async with planner.subscribe(*codes, maxsize=1024) as inbox:
            await vision.send_transfer(
                "planner", CONTENT_BLOCKED, encode_blocked(5.0, blocked), chunk_bytes=64
            )
            body = None
            while body is None:
                body = rx.offer((await _next(inbox)).message)
        assert np.array_equal(decode_blocked(body)[1], blocked)


async def test_bad_payload_is_counted_and_the_subscriber_keeps_running(
    caplog: pytest.LogCaptureFixture,
) -> None:
    async with MemoryTransport("bad") as t:
        controller, planner = Bus(t, party="controller"), Bus(t, party="planner")
        async with controller.subscribe(Code.STOP) as inbox:
            await t.publish("workcell/rm501/planner/controller/stop", b"\x81\xa1v\x02")
            await t.publish("workcell/rm501/planner/controller/stop", b"\x82\xa1v\x01\xa1c\xa3all")
            await t.publish(
                "workcell/rm501/toaster/controller/stop", encode(Stop("x"))
            )  # unknown key
            await t.publish("workcell/rm501/planner/controller/stop", bytes(MAX_PAYLOAD_BYTES + 1))
            await planner.send("controller", Stop("collision"))
            assert (await _next(inbox)).message == Stop("collision")
        assert controller.stats.rejected == 4 and controller.stats.reasons == {"undecodable": 4}
        assert controller.stats.received == 1
        logged = caplog.text
        for reason in (
            "schema version 2",
            "unknown message code 'all'",
            "unknown party",
            "exceeds",
        ):
            assert reason in logged


async def test_links_carry_sends_to_their_peer_and_subscriptions_hear_all() -> None:
    async with (
        MemoryTransport("zen") as main,
        MemoryTransport("cable-v") as cable_v,
        MemoryTransport("cable-p") as cable_p,
    ):
        vision = Bus(main, party="vision", links={"planner": cable_v})
        planner = Bus(main, party="planner", links={"vision": cable_p})
        # cable_v and cable_p are two different hubs here; join them as one cable:
        planner_on_cable = Bus(cable_v, party="planner")
        seen_on_main: list[str] = []
        async with main.subscribe("workcell/**") as spy, planner_on_cable.subscribe() as inbox:
            await vision.send("planner", AllClear(1.0))
            assert (await _next(inbox)).message == AllClear(1.0)
            await vision.send("controller", AllClear(2.0))  # no link: default transport
            async with asyncio.timeout(TIMEOUT_S):
                seen_on_main.append((await anext(spy)).key)
        assert seen_on_main == ["workcell/rm501/vision/controller/all-clear"]
        assert planner.link("vision") is cable_p and planner.link("controller") is main


async def test_latest_only_keeps_the_newest_and_fifo_counts_drops() -> None:
    async with MemoryTransport("drops") as t:
        sim, vision = Bus(t, party="sim"), Bus(t, party="vision")
        async with (
            vision.subscribe(Code.ALL_CLEAR, maxsize=2, latest_only=True) as latest,
            vision.subscribe(Code.ALL_CLEAR, maxsize=2) as fifo,
        ):
            for i in range(5):
                await sim.send("vision", AllClear(float(i)))
            assert [(await _next(latest)).message.frame_t for _ in range(2)] == [3.0, 4.0]  # type: ignore[attr-defined]
            assert [(await _next(fifo)).message.frame_t for _ in range(2)] == [0.0, 1.0]  # type: ignore[attr-defined]
        assert t.stats.dropped + vision.stats.dropped == 6  # 3 per subscription, wherever queued


async def test_liveliness_announce_and_watch() -> None:
    async with MemoryTransport("alive") as t:
        controller, vision = Bus(t, party="controller"), Bus(t, party="vision")
        async with controller.watch_alive("vision") as states:
            async with vision.announce():
                async with asyncio.timeout(TIMEOUT_S):
                    assert await anext(states) is True
            async with asyncio.timeout(TIMEOUT_S):
                assert await anext(states) is False
        async with vision.announce(), controller.watch_alive("vision") as late:
            async with asyncio.timeout(TIMEOUT_S):
                assert await anext(late) is True  # already alive when the watch starts


async def test_a_party_is_up_only_once_it_is_subscribed() -> None:
    """announce_when_subscribed(2): no token while one subscription is open; the token
    with the second, so a message sent on seeing the party UP is heard; gone when the
    task is cancelled."""
    async with MemoryTransport("alive-subscribed") as t:
        controller, vision = Bus(t, party="controller"), Bus(t, party="vision")
        seen: asyncio.Queue[bool] = asyncio.Queue()

        async def watch() -> None:
            async with controller.watch_alive("vision") as states:
                async for up in states:
                    seen.put_nowait(up)

        async with asyncio.TaskGroup() as tg:
            watcher = tg.create_task(watch())
            announcing = tg.create_task(vision.announce_when_subscribed(2))
            async with vision.subscribe(Code.ROBOT_ENTERING, sender="controller"):
                # the announcer has seen the first subscription (it clears the event it waits
                # on) and gone back to waiting
                await wait_until(lambda: not vision._subscribed.is_set(), TIMEOUT_S)
                assert seen.empty()  # one of two subscriptions: not UP yet
                async with vision.subscribe(Code.ALL_CLEAR, sender="controller") as inbox:
                    async with asyncio.timeout(TIMEOUT_S):
                        assert await seen.get() is True
                    await controller.send("vision", AllClear(1.0))
                    assert (await _next(inbox)).message == AllClear(1.0)
            announcing.cancel()
            async with asyncio.timeout(TIMEOUT_S):
                assert await seen.get() is False
            watcher.cancel()


async def test_announcing_gives_up_waiting_for_subscriptions_with_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    async with MemoryTransport("alive-timeout") as t:
        controller, vision = Bus(t, party="controller"), Bus(t, party="vision")
        async with controller.watch_alive("vision") as states, asyncio.TaskGroup() as tg:
            announcing = tg.create_task(vision.announce_when_subscribed(3, timeout_s=0.1))
            async with asyncio.timeout(TIMEOUT_S):
                assert await anext(states) is True
            announcing.cancel()
    assert "0 of 3 subscriptions" in caplog.text


async def test_closing_the_link_ends_a_liveliness_watch_too() -> None:
    """As on zenoh and serial: the base class ends every iteration waiting on a closed link."""
    async with MemoryTransport("alive-close") as t, t.watch_liveliness("workcell/**") as changes:
        await t.close()
        async with asyncio.timeout(TIMEOUT_S):
            assert [change async for change in changes] == []


def test_bus_rejects_unknown_parties() -> None:
    with pytest.raises(ValueError, match="unknown party 'toaster'"):
        Bus(MemoryTransport("x"), party="toaster")


async def test_cells_are_isolated_and_closing_the_link_ends_a_subscription() -> None:
    async with MemoryTransport("two-cells") as t:
        a_vision, b_planner = (
            Bus(t, cell="cell-a", party="vision"),
            Bus(t, cell="cell-b", party="planner"),
        )
        a_planner = Bus(t, cell="cell-a", party="planner")
        async with b_planner.subscribe() as b_inbox, a_planner.subscribe() as a_inbox:
            await a_vision.send("planner", AllClear(1.0))
            assert (await _next(a_inbox)).key.cell == "cell-a"
            await t.close()
            async with asyncio.timeout(TIMEOUT_S):
                assert [e async for e in b_inbox] == []  # cell-b heard nothing; iteration ended
