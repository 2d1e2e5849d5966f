"""`workcell monitor` as a process on a real Zenoh router: it serves what the bus says and
stops cleanly on SIGTERM (the browser test covers the page; this needs no Chromium)."""

from __future__ import annotations

import asyncio
import json
import signal
import time
from pathlib import Path
from typing import Any

import aiohttp

from protocol.bus import Bus
from protocol.messages import State
from protocol.transport.zenoh import ZenohTransport
from tests.processes import workcell_process

TIMEOUT_S = 30.0


async def test_monitor_serves_the_bus_and_exits_0_on_sigterm(tcp_port: int, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    args = ["--port", "0", "--mode", "client", "--connect", endpoint, "--cell", "m"]
    async with (
        ZenohTransport("router", listen=[endpoint]),
        ZenohTransport("client", connect=[endpoint]) as client,
        workcell_process("monitor", args, tmp_path / "monitor.log") as proc,
    ):
        controller = Bus(client, cell="m", party="controller")
        assert proc.stdout is not None
        async with asyncio.timeout(TIMEOUT_S):
            line = (await proc.stdout.readline()).decode()
        assert line.startswith("monitor on http://127.0.0.1:"), line
        url = line.split()[-1]
        state = State(
            t=time.time(),
            q_deg=(60.0, 10.0, 150.0),
            target_deg=(60.0, 10.0, 150.0),
            dacs=(128, 128, 128),
            mode="idle-task",
            path_id=0,
            move=0,
        )
        snapshot: dict[str, Any] = {}
        async with (
            controller.announce(),
            aiohttp.ClientSession() as http,
            asyncio.timeout(TIMEOUT_S),
            http.ws_connect(url.replace("http", "ws") + "ws") as page,
        ):
            while not (snapshot.get("arm") and snapshot["alive"]["controller"]):
                await controller.send("planner", state)  # until the monitor's route is up
                msg = await page.receive()
                if msg.type == aiohttp.WSMsgType.TEXT:
                    snapshot = json.loads(msg.data)
        assert snapshot["arm"]["q_deg"] == [60.0, 10.0, 150.0]
        proc.send_signal(signal.SIGTERM)
        async with asyncio.timeout(TIMEOUT_S):
            assert await proc.wait() == 0
