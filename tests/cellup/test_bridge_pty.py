"""`workcell bridge` as a real process: real router, real pty cable, real serial and zenoh ends."""

from __future__ import annotations

import asyncio
import sys
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack

import pytest

from protocol.bus import Bus
from protocol.codes import Code
from protocol.credentials import credentials_from, user_name, users_file
from protocol.messages import MoveFlags, Stop, ViaPoint
from protocol.transport.serial import SerialTransport
from protocol.transport.zenoh import ZenohTransport
from services.cellup.commands import router_argv
from services.cellup.ptypair import PtyPair
from services.cellup.runner import wait_for_port
from services.cellup.supervisor import ProcessSupervisor, workcell_argv

CELL = "bridge-test"


@pytest.fixture
async def router(tcp_port: int) -> AsyncIterator[tuple[ProcessSupervisor, str]]:
    async with ProcessSupervisor(
        lambda name, line: print(f"[{name}] {line}", file=sys.stderr)
    ) as sup:
        endpoint = f"tcp/127.0.0.1:{tcp_port}"
        await sup.start("router", workcell_argv(router_argv(endpoint, [CELL])))
        await wait_for_port(tcp_port, 20)
        yield sup, endpoint


async def test_bridge_joins_a_pty_line_to_zenoh_as_the_planner(
    router: tuple[ProcessSupervisor, str],
) -> None:
    sup, endpoint = router
    async with PtyPair("test") as cable:
        await sup.start(
            "bridge",
            workcell_argv(
                [
                    "bridge",
                    "--serial",
                    cable.url("b"),
                    "--party",
                    "planner",
                    "--mode",
                    "client",
                    "--connect",
                    endpoint,
                    "--cell",
                    CELL,
                ]
            ),
        )
        line = SerialTransport(cable.a_path)
        # the router made the cell's users file; the bridge is the planner on the network
        controller_login = credentials_from(users_file(CELL), user_name(CELL, "controller"))
        net = ZenohTransport("client", [endpoint], credentials=controller_login)
        async with line, net:
            planner = Bus(line, cell=CELL, party="planner")  # the machine on the cable
            controller = Bus(net, cell=CELL, party="controller")  # a daemon on zenoh
            async with (
                AsyncExitStack() as planner_token,
                controller.announce(),
                planner.subscribe(Code.VIA_POINT) as at_planner,
                controller.subscribe(Code.STOP) as at_controller,
                controller.watch_alive("planner") as planner_alive,
                planner.watch_alive("controller") as controller_alive,
            ):
                await planner_token.enter_async_context(planner.announce())
                async with asyncio.timeout(20):
                    assert (
                        await anext(planner_alive) is True
                    )  # the line's heartbeat, mirrored onto zenoh
                    assert (
                        await anext(controller_alive) is True
                    )  # zenoh's token, mirrored down the line
                    via = ViaPoint(4, 2, MoveFlags.VITAL, (90.0, 30.0, 120.0), 12.5)
                    await controller.send("planner", via)  # zenoh → line
                    assert (await anext(at_planner)).message == via
                    await planner.send("controller", Stop("peak detector"))  # line → zenoh
                    got = await anext(at_controller)
                    assert got.message == Stop("peak detector") and got.key.sender == "planner"
                # garbage on the line: the bridge survives and the next good message still crosses
                await line._send_urgent(b"\x00\x13\x37garbage\x00", wait=True)  # noqa: SLF001 - raw bytes
                await planner.send("controller", Stop("again"))
                async with asyncio.timeout(10):
                    assert (await anext(at_controller)).message == Stop("again")
                await planner_token.aclose()  # the machine on the cable stops its heartbeat
                async with asyncio.timeout(15):
                    assert await anext(planner_alive) is False  # so its token goes on zenoh
        assert await sup.stop("bridge") == 0
