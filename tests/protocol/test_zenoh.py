"""The zenoh transport with real sessions on loopback: a router-mode session and clients/peers."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import numpy as np
import pytest

from protocol.bus import Bus
from protocol.codes import Code
from protocol.errors import LinkClosed, LinkTimeout
from protocol.messages import CONTENT_BLOCKED, AllClear, Frame, State, Stop
from protocol.runtime import (
    Shutdown,
    add_bus_arguments,
    bus_config_from_args,
    open_bus,
    wait_for_signals,
)
from protocol.transfer import TransferReceiver, decode_blocked, encode_blocked
from protocol.transport import open_transport
from protocol.transport.base import open_retrying
from protocol.transport.zenoh import ZenohTransport, send_policy
from tests.waiting import wait_until

TIMEOUT_S = 5.0


@asynccontextmanager
async def router(port: int) -> AsyncIterator[ZenohTransport]:
    async with ZenohTransport("router", listen=[f"tcp/127.0.0.1:{port}"]) as r:
        yield r


def client(port: int) -> ZenohTransport:
    return ZenohTransport("client", connect=[f"tcp/127.0.0.1:{port}"])


class CountedClient(ZenohTransport):
    """A client session that counts its attempts to open."""

    def __init__(self, port: int) -> None:
        super().__init__("client", connect=[f"tcp/127.0.0.1:{port}"])
        self.attempts = 0

    async def open(self) -> None:
        self.attempts += 1
        await super().open()


async def test_open_transport_builds_the_zenoh_config(tcp_port: int) -> None:
    t = open_transport(f"zenoh:?mode=client&connect=tcp/127.0.0.1:{tcp_port}")
    assert isinstance(t, ZenohTransport)
    conf = t.config()
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == [f"tcp/127.0.0.1:{tcp_port}"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    peer = ZenohTransport().config()  # narrow by default: loopback, no multicast scouting
    assert json.loads(peer.get_json("scouting/multicast/enabled")) is False
    assert json.loads(peer.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    router_conf = ZenohTransport("router").config()
    assert json.loads(router_conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    scouting = ZenohTransport(scout=True).config()
    assert json.loads(scouting.get_json("scouting/multicast/enabled")) is True
    with pytest.raises(ValueError, match="needs at least one --connect"):
        ZenohTransport("client")


async def test_messages_and_transfers_through_a_router(tcp_port: int) -> None:
    blocked = np.random.default_rng(42).random((61, 29, 19)) < 0.2
    async with router(tcp_port), client(tcp_port) as a, client(tcp_port) as b:
        vision, planner = Bus(a, party="vision"), Bus(b, party="planner")
        codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE, Code.STOP)
        async with planner.subscribe(*codes, maxsize=4096) as inbox:
            for code in codes:
                await vision.wait_matched("planner", code, TIMEOUT_S)
            await vision.send("planner", Stop("first"))
            await vision.send_transfer(
                "planner", CONTENT_BLOCKED, encode_blocked(5.0, blocked), chunk_bytes=512
            )
            rx = TransferReceiver(CONTENT_BLOCKED)
            async with asyncio.timeout(TIMEOUT_S):
                first = await anext(inbox)
                assert first.message == Stop("first") and first.key.sender == "vision"
                body = None
                while body is None:
                    body = rx.offer((await anext(inbox)).message)
        assert np.array_equal(decode_blocked(body)[1], blocked)
        assert rx.stats.dropped == 0


async def test_a_one_mib_frame_gets_through(tcp_port: int) -> None:
    frame = Frame(seq=1, t=0.0, width=1024, height=1024, encoding="gray8", data=os.urandom(1 << 20))
    async with router(tcp_port), client(tcp_port) as a, client(tcp_port) as b:
        sim, vision = Bus(a, party="sim"), Bus(b, party="vision")
        async with vision.subscribe(Code.FRAME, latest_only=True, maxsize=2) as frames:
            await sim.wait_matched("vision", Code.FRAME, TIMEOUT_S)
            await sim.send("vision", frame)
            async with asyncio.timeout(TIMEOUT_S):
                assert (await anext(frames)).message == frame


async def test_garbage_on_the_wire_is_counted_and_skipped(tcp_port: int) -> None:
    async with router(tcp_port), client(tcp_port) as a, client(tcp_port) as b:
        controller = Bus(b, party="controller")
        async with controller.subscribe(Code.STOP) as inbox:
            planner = Bus(a, party="planner")
            await planner.wait_matched("controller", Code.STOP, TIMEOUT_S)
            await a.publish("workcell/rm501/planner/controller/stop", b"\xff\x00garbage")
            await planner.send("controller", Stop("real"))
            async with asyncio.timeout(TIMEOUT_S):
                assert (await anext(inbox)).message == Stop("real")
        assert controller.stats.rejected == 1


async def test_liveliness_across_sessions(tcp_port: int) -> None:
    async with router(tcp_port), client(tcp_port) as a:
        controller = Bus(a, party="controller")
        async with controller.watch_alive("vision") as states:
            async with client(tcp_port) as b:
                async with Bus(b, party="vision").announce():
                    async with asyncio.timeout(TIMEOUT_S):
                        assert await anext(states) is True
                async with asyncio.timeout(TIMEOUT_S):
                    assert await anext(states) is False


async def test_open_retrying_waits_for_the_router_and_gives_up_at_the_deadline(
    tcp_port: int,
) -> None:
    with pytest.raises(LinkClosed, match="gave up"):
        await open_retrying(client(tcp_port), timeout_s=0.5, retry_s=0.1)

    late = CountedClient(tcp_port)
    opening = asyncio.create_task(
        open_retrying(late, timeout_s=TIMEOUT_S, retry_s=0.1), name="test.open"
    )
    await wait_until(lambda: late.attempts >= 2, TIMEOUT_S, what="a retry after a failure")
    assert not opening.done()
    async with router(tcp_port):
        await opening
        await late.close()


async def test_open_bus_from_arguments(tcp_port: int) -> None:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args(
        [
            "--connect",
            f"tcp/127.0.0.1:{tcp_port}",
            "--mode",
            "client",
            "--cell",
            "cell2",
            "--link",
            "sim=memory://sim-cable",
        ]
    )
    async with router(tcp_port), open_bus(bus_config_from_args(args), "controller") as bus:
        assert bus.cell == "cell2" and bus.party == "controller"
        assert isinstance(bus.transport, ZenohTransport) and bus.transport.lease_s == 3.0
        assert bus.link("sim").url == "memory://sim-cable"
        sent = Bus(bus.links["sim"], party="sim", cell="cell2")
        async with bus.subscribe(Code.ALL_CLEAR, sender="sim") as inbox:
            await sent.send("controller", AllClear(5.0))
            async with asyncio.timeout(TIMEOUT_S):
                assert (await anext(inbox)).message == AllClear(5.0)


async def test_wait_for_signals_raises_shutdown() -> None:
    default = signal.getsignal(signal.SIGTERM)
    waiter = asyncio.create_task(wait_for_signals(), name="test.signals")
    await wait_until(lambda: signal.getsignal(signal.SIGTERM) != default, what="a handler")
    os.kill(os.getpid(), signal.SIGTERM)
    with pytest.raises(Shutdown, match="SIGTERM"):
        async with asyncio.timeout(TIMEOUT_S):
            await waiter


async def test_remote_register_map_over_zenoh(tcp_port: int) -> None:
    from protocol.g64 import G64Arm, MemoryRegisterMap, open_register_map, serve_register_map

    backend = MemoryRegisterMap()
    async with router(tcp_port), client(tcp_port) as sim_side:
        server = asyncio.create_task(
            serve_register_map(Bus(sim_side, party="sim"), backend), name="test.g64"
        )
        try:
            url = f"zenoh:?mode=client&connect=tcp/127.0.0.1:{tcp_port}&server=sim"
            async with open_register_map(url, timeout_s=1.0) as regmap:
                reading = await G64Arm(regmap).cycle((0xA0, 0x80, 0x60))
                assert reading.counts == (0, 0, 0)
                assert await backend.read([0xAF404, 0xAF504]) == b"\xa0\x60"
        finally:
            server.cancel()
            await asyncio.gather(server, return_exceptions=True)


async def test_closing_the_session_ends_a_subscription(tcp_port: int) -> None:
    async with router(tcp_port):
        t = client(tcp_port)
        async with t, Bus(t, party="planner").subscribe(Code.STOP) as inbox:
            await t.close()
            async with asyncio.timeout(TIMEOUT_S):
                assert [e async for e in inbox] == []


def test_send_policy_drops_telemetry_and_late_bus_cycles_and_blocks_commands() -> None:
    import zenoh

    assert send_policy("workcell/c/sim/vision/frame").droppable
    assert send_policy("workcell/c/controller/planner/state").droppable
    g64 = send_policy("workcell/c/controller/sim/g64-request")
    assert g64.droppable and g64.priority == zenoh.Priority.REAL_TIME
    assert not send_policy("workcell/c/planner/controller/stop").droppable
    assert not send_policy("workcell/c/vision/planner/blocked").droppable
    assert not send_policy("not/a/workcell/key").droppable


async def test_a_stalled_command_put_times_out_without_stalling_the_loop(tcp_port: int) -> None:
    """Back-pressure on a command is a LinkTimeout after the deadline; telemetry and the
    event loop go on meanwhile (the sender thread is held up here the way a full zenoh
    queue would hold up a blocking put)."""
    release = threading.Event()
    async with router(tcp_port), client(tcp_port) as a, client(tcp_port) as b:
        a.command_timeout_s = 0.3
        sender, receiver = Bus(a, party="planner"), Bus(b, party="controller")
        async with receiver.subscribe(Code.STOP, Code.STATE, sender="*") as inbox:
            await sender.wait_matched("controller", Code.STOP, TIMEOUT_S)
            await sender.send("controller", Stop("first"))
            assert a._sender is not None
            a._sender.submit(release.wait, TIMEOUT_S)  # the sender thread is now stuck
            ticks = 0

            async def ticker() -> None:
                nonlocal ticks
                while True:
                    await asyncio.sleep(0.01)  # time is what is tested: the loop keeps ticking
                    ticks += 1

            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(ticker())
                with pytest.raises(LinkTimeout):
                    await sender.send("controller", Stop("stuck"))
                await sender.send("controller", _state())  # telemetry does not wait
                task.cancel()
            assert ticks >= 5  # the loop ran while the command waited
            release.set()
            async with asyncio.timeout(TIMEOUT_S):
                got = [(await anext(inbox)).message for _ in range(3)]
            assert [type(m).__name__ for m in got].count("Stop") == 2
            assert any(type(m).__name__ == "State" for m in got)


def _state() -> State:
    return State(
        t=0.0,
        q_deg=(0.0, 0.0, 180.0),
        target_deg=(0.0, 0.0, 180.0),
        dacs=(128, 128, 128),
        mode="idle-task",
        path_id=0,
        move=0,
    )
