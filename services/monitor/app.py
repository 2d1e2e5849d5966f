"""The monitor: bus listeners and a loopback web server in one TaskGroup.

    bus (read-only) ──▶ MonitorState ──▶ publisher (≤ 5 Hz) ──▶ one push loop per page
                                          JSON snapshot + PNG frame        (WebSocket /ws)

The monitor only listens: it sends nothing on the bus and holds no liveliness token, so
the cell runs the same with or without it.  The publisher renders the state at a fixed
rate (`MonitorOptions.period_s`), whatever the bus rate; each connected page has its own
push loop that sends the newest render it has not sent yet, so a slow page skips renders
instead of queueing them, and a page that does not take a message within
`send_timeout_s` is closed.  The camera frame is PNG-encoded (OpenCV, in a worker thread)
only when a new one has arrived.

HTTP: `/` the page, `/static/…` its script and style, `/ws` the live feed (text: the JSON
snapshot of `MonitorState.snapshot`; binary: the latest camera frame as PNG),
`/state.json` the same snapshot once (for scripts and curl).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from importlib.resources import files

import cv2
import numpy as np
from aiohttp import WSCloseCode, WSMsgType, web

from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import Frame
from protocol.runtime import Shutdown, bus_config_from_args, open_bus, wait_for_signals
from services.monitor import DEFAULT_PORT
from services.monitor.state import OBSERVED, WATCHED_PARTIES, MonitorState

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
"""The page is served on loopback only: it shows the cell to whoever can reach it."""

BUS_PARTY = "operator"
"""Who the monitor is on the bus (it never sends); to the router it is the read-only
`observer` (`BusConfig.as_observer`), credentials from the same `add_bus_arguments` options
as every command's."""

STATIC = files("services.monitor") / "static"
_CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}


@dataclass(frozen=True, slots=True)
class MonitorOptions:
    """How the monitor serves the page.

    Args:
        port: TCP port on 127.0.0.1 (0: a free one, printed at start-up).
        period_s: how often the page gets a new snapshot and frame (0.2 s: 5 per second).
        send_timeout_s: a page that does not take one message within this is dropped.
    """

    port: int = DEFAULT_PORT
    period_s: float = 0.2
    send_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be 0-65535, got {self.port}")
        if not self.period_s > 0 or not self.send_timeout_s > 0:
            raise ValueError("period_s and send_timeout_s must be > 0")


def encode_png(frame: Frame) -> bytes:
    """A gray8 frame as PNG bytes (blocking: run it in a worker thread)."""
    image = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width)
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"frame {frame.seq}: OpenCV could not encode it as PNG")
    return bytes(png.tobytes())


class Monitor:
    """The state, its renders and the web application around them.

    Args:
        state: what the bus tasks keep up to date.
        options: serving options.
    """

    def __init__(self, state: MonitorState, options: MonitorOptions) -> None:
        self.state = state
        self.options = options
        self.render_text = ""
        self.render_png = b""
        self.render_version = 0
        self.png_version = 0
        self._rendered = asyncio.Condition()
        self._pages: set[web.WebSocketResponse] = set()
        self._last_frame_seq: int | None = None

    # -- bus side -----------------------------------------------------------------------
    async def observe(self, bus: Bus) -> None:
        """Feed every decoded message of the cell to the state."""
        async with bus.subscribe(*OBSERVED, sender="*", recipient="*", maxsize=4096) as envelopes:
            async for envelope in envelopes:
                with bus.guard(envelope):
                    self.state.offer(envelope.key, envelope.message, time.time())

    async def watch_frames(self, bus: Bus) -> None:
        """Keep the newest camera frame (sim → vision); older ones are dropped unread."""
        async with bus.subscribe(
            Code.FRAME, sender="sim", recipient="vision", maxsize=1, latest_only=True
        ) as frames:
            async for envelope in frames:
                with bus.guard(envelope):
                    if isinstance(envelope.message, Frame):
                        self.state.offer_frame(envelope.message)

    async def watch_alive(self, bus: Bus, party: str) -> None:
        """Follow one daemon's liveliness token."""
        async with bus.watch_alive(party) as changes:
            async for up in changes:
                self.state.set_alive(party, up, time.time())

    # -- renders ------------------------------------------------------------------------
    async def render_once(self) -> None:
        """Render the state as the next message for the pages (a new PNG if a new frame).

        The frame and the snapshot change together, after the encoding: a page never gets
        a frame with the snapshot of before it."""
        frame = self.state.frame
        png = None
        if frame is not None and frame.seq != self._last_frame_seq:
            self._last_frame_seq = frame.seq
            try:
                png = await asyncio.to_thread(encode_png, frame)
            except ValueError as err:
                log.warning("%s", err)
        text = json.dumps(self.state.snapshot(), separators=(",", ":"))
        async with self._rendered:
            if png is not None:
                self.render_png = png
                self.png_version += 1
            self.render_text = text
            self.render_version += 1
            self._rendered.notify_all()

    async def publish(self) -> None:
        """Render at the page rate until cancelled."""
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            await self.render_once()
            next_t = max(next_t + self.options.period_s, loop.time())
            await asyncio.sleep(next_t - loop.time())

    # -- web side -----------------------------------------------------------------------
    def application(self) -> web.Application:
        """The aiohttp application: the page, its static files, the feed."""
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/state.json", self._state_json)
        app.router.add_get("/ws", self._feed)
        return app

    async def _index(self, request: web.Request) -> web.Response:
        return await self._file("index.html")

    async def _static(self, request: web.Request) -> web.Response:
        return await self._file(request.match_info["name"])

    async def _file(self, name: str) -> web.Response:
        resource = STATIC / name
        suffix = "." + name.rpartition(".")[2]
        if "/" in name or suffix not in _CONTENT_TYPES or not resource.is_file():
            raise web.HTTPNotFound()
        body = await asyncio.to_thread(resource.read_bytes)
        return web.Response(
            body=body,
            content_type=_CONTENT_TYPES[suffix],
            charset="utf-8",
            headers={"Cache-Control": "no-store"},
        )

    async def _state_json(self, request: web.Request) -> web.Response:
        return web.json_response(self.state.snapshot())

    async def _feed(self, request: web.Request) -> web.WebSocketResponse:
        page = web.WebSocketResponse(heartbeat=10.0)
        await page.prepare(request)
        self._pages.add(page)
        log.info("page connected from %s", request.remote)
        try:
            async with asyncio.TaskGroup() as tg:
                pusher = tg.create_task(self._push(page), name="monitor.push")
                async for msg in page:  # the page sends nothing; reading handles its close
                    if msg.type == WSMsgType.ERROR:
                        break
                pusher.cancel()
        finally:
            self._pages.discard(page)
            log.info("page from %s gone", request.remote)
        return page

    async def _next_render(self, after: int) -> int:
        """Wait for a render newer than `after`; its version."""
        async with self._rendered:
            await self._rendered.wait_for(lambda: self.render_version > after)
            return self.render_version

    async def _push(self, page: web.WebSocketResponse) -> None:
        """Send each new render to one page; skip renders it was too slow for."""
        sent_version = sent_png = 0
        while not page.closed:
            sent_version = await self._next_render(sent_version)
            try:
                async with asyncio.timeout(self.options.send_timeout_s):
                    if self.png_version > sent_png:
                        sent_png = self.png_version
                        await page.send_bytes(self.render_png)
                    await page.send_str(self.render_text)
            except TimeoutError:
                log.warning(
                    "a page took no message for %.0f s: closing it", self.options.send_timeout_s
                )
                await page.close(code=WSCloseCode.TRY_AGAIN_LATER)
            except ConnectionError:
                return

    @contextlib.asynccontextmanager
    async def serve(self) -> AsyncIterator[int]:
        """Serve on 127.0.0.1 while the context is open; yields the bound port."""
        runner = web.AppRunner(self.application(), handle_signals=False, access_log=None)
        await runner.setup()
        try:
            site = web.TCPSite(runner, HOST, self.options.port)
            await site.start()
            yield int(runner.addresses[0][1])
        finally:
            await asyncio.gather(
                *(
                    page.close(code=WSCloseCode.GOING_AWAY, message=b"monitor stopping")
                    for page in self._pages
                )
            )
            await runner.cleanup()


async def run_monitor(
    bus: Bus,
    options: MonitorOptions,
    on_ready: Callable[[str], None] | None = None,
    state: MonitorState | None = None,
) -> None:
    """Run the monitor's tasks on an open bus until cancelled.

    Args:
        bus: the session to listen on (the monitor never sends on it).
        options: serving options.
        on_ready: called with the page's URL once the server listens.
        state: the state to keep (default: a fresh one).
    """
    monitor = Monitor(state or MonitorState(), options)
    async with monitor.serve() as port, asyncio.TaskGroup() as tg:
        tg.create_task(monitor.observe(bus), name="monitor.observe")
        tg.create_task(monitor.watch_frames(bus), name="monitor.frames")
        for party in WATCHED_PARTIES:
            tg.create_task(monitor.watch_alive(bus, party), name=f"monitor.alive.{party}")
        tg.create_task(monitor.publish(), name="monitor.publish")
        if on_ready is not None:
            on_ready(f"http://{HOST}:{port}/")


async def run(args: argparse.Namespace, options: MonitorOptions) -> None:
    """`workcell monitor`: open the bus, serve the page, stop on SIGINT/SIGTERM."""

    def ready(url: str) -> None:
        print(f"monitor on {url}", flush=True)  # the line `workcell up --monitor` shows

    async with open_bus(bus_config_from_args(args).as_observer(), BUS_PARTY) as bus:
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(wait_for_signals(), name="monitor.signals")
                tg.create_task(run_monitor(bus, options, ready), name="monitor.run")
        except* Shutdown:
            log.info("monitor stopped")
