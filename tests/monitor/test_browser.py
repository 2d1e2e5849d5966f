"""The must-show test: a real cell, `workcell up --monitor`'s monitor, and the page in Chromium.

The cell runs the short §6.6 demonstration (real router and daemons as processes, the
monitor as one more supervised child, exactly as `workcell up --monitor PORT` starts it).
Headless Chromium (Debian's `chromium`) opens the page; the test drives it over the
DevTools protocol (a WebSocket, with aiohttp's client) and reads the state the page
mirrors into `<body data-…>`: it must see the arm's drawn angles change and the beer can
appear, with the camera frames, the planned path and vision's BLOCKED units on the page.
A screenshot of that moment is saved in the test's temporary folder (docs/monitor.png
was taken this way).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import shutil
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from services.cellup.runner import Cell, CellOptions, wait_for_port
from sim.scenario import load_scenario
from tests.conftest import free_tcp_port
from tests.e2e.conftest import FAST_START, SHORT_DEMO
from tests.waiting import wait_until

CHROMIUM = shutil.which("chromium")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.timeout(150),
    pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed"),
]

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-domain-reliability",  # and these two: nothing leaves the machine
    "--disable-client-side-phishing-detection",
    "--no-default-browser-check",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",
    "--window-size=1300,1080",
)


class DevTools:
    """A minimal Chrome DevTools protocol client: one page, commands answered by id."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self._ws = ws
        self._ids = itertools.count(1)
        self.session = ""

    async def call(self, method: str, timeout_s: float = 15.0, **params: Any) -> dict[str, Any]:
        msg_id = next(self._ids)
        request: dict[str, Any] = {"id": msg_id, "method": method, "params": params}
        if self.session:
            request["sessionId"] = self.session
        await self._ws.send_json(request)
        async with asyncio.timeout(timeout_s):
            while True:  # events arrive in between: skip them
                reply = json.loads((await self._ws.receive()).data)
                if reply.get("id") == msg_id:
                    if "error" in reply:
                        raise AssertionError(f"{method}: {reply['error']}")
                    result: dict[str, Any] = reply["result"]
                    return result

    async def open(self, url: str) -> None:
        """Open `url` in a new tab; later commands go to it."""
        target = await self.call("Target.createTarget", url=url)
        attached = await self.call(
            "Target.attachToTarget", targetId=target["targetId"], flatten=True
        )
        self.session = attached["sessionId"]

    async def dataset(self) -> dict[str, str]:
        """The page's `<body data-…>` state."""
        result = await self.call(
            "Runtime.evaluate",
            expression="JSON.stringify(document.body ? document.body.dataset : {})",  # loading
            returnByValue=True,
        )
        data: dict[str, str] = json.loads(result["result"]["value"])
        return data


@asynccontextmanager
async def chromium(profile: Path) -> AsyncIterator[DevTools]:
    """Headless Chromium with no page yet, driven over DevTools (`DevTools.open` opens one)."""
    assert CHROMIUM is not None
    browser = await asyncio.create_subprocess_exec(
        CHROMIUM,
        *CHROMIUM_FLAGS,
        f"--user-data-dir={profile}",
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    drain: asyncio.Task[bytes] | None = None
    try:
        assert browser.stderr is not None
        async with asyncio.timeout(30):
            while True:  # Chromium prints its DevTools endpoint once it listens
                line = (await browser.stderr.readline()).decode(errors="replace")
                if not line:
                    raise AssertionError("chromium exited before its DevTools endpoint was up")
                if line.startswith("DevTools listening on "):
                    endpoint = line.split()[-1]
                    break
        drain = asyncio.create_task(browser.stderr.read(), name="test.chromium.stderr")
        async with aiohttp.ClientSession() as http, http.ws_connect(endpoint, max_msg_size=0) as ws:
            tools = DevTools(ws)
            yield tools
            tools.session = ""
            await tools.call("Browser.close")
    finally:
        if browser.returncode is None:
            with contextlib.suppress(ProcessLookupError):  # it may be exiting already
                browser.terminate()
        async with asyncio.timeout(15):
            await browser.wait()
        if drain is not None:
            await drain


async def watch_page(page: DevTools, port: int, screenshot: Path, timeout_s: float) -> None:
    """Open the page as soon as the monitor serves it; read its state until it has shown the
    arm's angles changing and the can with vision's BLOCKED units and a planned path; take
    the screenshot at that moment."""
    await wait_for_port(port, timeout_s)
    await page.open(f"http://127.0.0.1:{port}/")
    first: dict[str, str] | None = None
    moved = can_shown = False
    data: dict[str, str] = {}

    async def shown() -> bool:
        nonlocal data, first, moved, can_shown
        data = await page.dataset()
        if data.get("connected") != "true" or not data.get("theta1"):
            return False
        first = first or data
        moved = moved or abs(float(data["theta1"]) - float(first["theta1"])) > 5.0
        if not can_shown and (
            int(data["obstacles"]) >= 1
            and int(data["blocked"]) > 0
            and int(data["pathMoves"]) > 0
            and int(data["frames"]) > 0
        ):
            can_shown = True
            shot = await page.call("Page.captureScreenshot", format="png")
            png = base64.b64decode(shot["data"])
            await asyncio.to_thread(screenshot.write_bytes, png)
        return moved and can_shown

    try:
        await wait_until(shown, timeout_s, poll_s=0.2)  # the page is read over the DevTools link
    except AssertionError:
        raise AssertionError(
            f"within {timeout_s:g} s: the arm's drawn angles changed {moved}, the can shown with"
            f" BLOCKED units and a path {can_shown}; the page says {data}"
        ) from None


async def test_the_page_shows_the_arm_moving_and_the_can_appearing(tmp_path: Path) -> None:
    port = free_tcp_port()
    options = CellOptions(scenario=SHORT_DEMO, extra=FAST_START, cell="mon", monitor_port=port)
    screenshot = tmp_path / "monitor.png"
    # Chromium first, and the page opened as soon as the monitor serves it (the cell starts
    # it before the daemons): the can is on the bench for only ~9 s of the scenario.
    async with chromium(tmp_path / "profile") as page, asyncio.TaskGroup() as tg:
        watch = tg.create_task(watch_page(page, port, screenshot, 60), name="test.page")
        async with Cell(options) as cell:
            tasks = tg.create_task(
                cell.run_tasks(load_scenario(SHORT_DEMO).task_messages), name="test.tasks"
            )
            await watch
            tasks.cancel()  # the task was sent long ago; its repetitions need not finish
    assert (await asyncio.to_thread(screenshot.read_bytes)).startswith(b"\x89PNG")
    assert cell.supervisor.children["monitor"].exits == [0]  # stopped cleanly on SIGTERM
