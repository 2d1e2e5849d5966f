"""Every form of serial line: `serial://PATH`, a plain device path, and pyserial's URLs.

Real ptys (the `pty_cable` fixture), pyserial's own `loop://` and `spy://` handlers,
`socket://` across a TCP relay on loopback, and `rfc2217://` to pyserial's own RFC 2217
port manager on loopback: each opened by `serial.serial_for_url`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import threading
from collections.abc import AsyncIterator, Iterator

import pytest
import serial
import serial.rfc2217

from protocol.bus import Bus
from protocol.codes import Code
from protocol.g64 import RemoteRegisterMap, open_register_map
from protocol.messages import AllClear, Stop
from protocol.transport import Transport, open_transport, serial_port, split_query
from protocol.transport.serial import SerialTransport
from tests.protocol.conftest import PtyCable

TIMEOUT_S = 10.0


@pytest.mark.parametrize(
    ("url", "port"),
    [
        ("serial:///dev/ttyS9?baud=9600", "/dev/ttyS9"),
        ("/dev/ttyS9", "/dev/ttyS9"),
        ("/dev/ttyS9?baud=9600&arq=0", "/dev/ttyS9"),
        ("loop://", "loop://"),
        ("LOOP://?logging=debug&baud=9600", "LOOP://?logging=debug"),
        ("socket://127.0.0.1:7000?g64_deadline_ms=30", "socket://127.0.0.1:7000"),
        (
            "rfc2217://h:2217?ign_set_control&baud=9600&timeout=5",
            "rfc2217://h:2217?ign_set_control&timeout=5",
        ),
        ("spy:///dev/pts/3?file=log.txt", "spy:///dev/pts/3?file=log.txt"),
        ("zenoh", None),
        ("zenoh:?connect=tcp/127.0.0.1:7447", None),
        ("memory://hub", None),
        ("nosuch://x", None),
        ("ttyUSB0", None),
    ],
)
def test_the_port_each_url_names(url: str, port: str | None) -> None:
    assert serial_port(url) == port


def test_the_link_options_apply_to_every_form() -> None:
    for url in (
        "/dev/ttyS9?baud=9600&arq=0&g64_deadline_ms=5",
        "loop://?baud=9600&arq=0&g64_deadline_ms=5",
    ):
        t = open_transport(url)
        assert isinstance(t, SerialTransport)
        assert (t.baud, t.arq, t.g64_deadline_s) == (9600, False, 0.005)


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("serial://", "needs a device path"),
        ("/dev/ttyS9?speed=9600", r"unknown serial parameter\(s\) \['speed'\]"),
        ("loop://?baud=fast", "baud must be an integer"),
        ("/dev/ttyS9?arq=2", "arq must be 0 or 1"),
        ("nosuch://x", "unknown transport URL"),
    ],
)
def test_bad_serial_urls_are_refused(url: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        open_transport(url)


def test_split_query_keeps_the_rest_as_written() -> None:
    assert split_query("loop://?server=sim", {"server"}) == ("loop://", {"server": "sim"})
    assert split_query("rfc2217://h:1?ign_set_control&server=a&server=b", {"server"}) == (
        "rfc2217://h:1?ign_set_control",
        {"server": "b"},
    )
    assert split_query("zenoh", {"server"}) == ("zenoh", {})


def test_a_register_map_url_keeps_its_serial_form() -> None:
    remote = open_register_map("loop://?logging=info&server=bridge&baud=9600")
    assert isinstance(remote, RemoteRegisterMap) and remote.server_party == "bridge"
    line = remote.bus.transport
    assert isinstance(line, SerialTransport)
    assert (line.port, line.baud) == ("loop://?logging=info", 9600)


async def _stop_and_all_clear(a: Transport, b: Transport) -> None:
    """STOP from a to b and ALL-CLEAR back: a line that carries both ways."""
    planner, controller = Bus(a, party="planner"), Bus(b, party="controller")
    async with (
        controller.subscribe(Code.STOP) as c_in,
        planner.subscribe(Code.ALL_CLEAR, sender="controller") as p_in,
    ):
        await planner.send("controller", Stop("url"))
        await controller.send("planner", AllClear(2.0))
        async with asyncio.timeout(TIMEOUT_S):
            assert (await anext(c_in)).message == Stop("url")
            assert (await anext(p_in)).message == AllClear(2.0)


async def test_plain_device_paths_over_a_pty_cable(pty_cable: PtyCable) -> None:
    async with (
        open_transport(pty_cable.a_path) as a,
        open_transport(f"{pty_cable.b_path}?baud=57600") as b,
    ):
        await _stop_and_all_clear(a, b)


async def test_spy_url_wraps_a_pty_with_pyserials_own_options(
    pty_cable: PtyCable, capsys: pytest.CaptureFixture[str]
) -> None:
    async with (
        open_transport(f"serial://{pty_cable.a_path}") as a,
        open_transport(f"spy://{pty_cable.b_path}?color&baud=115200") as b,
    ):
        await _stop_and_all_clear(a, b)
    dump = capsys.readouterr().err  # pyserial's spy writes its hex dump to stderr
    assert " RX " in dump and " TX " in dump


async def test_loop_url_hears_itself() -> None:
    async with open_transport("loop://") as line:
        async with Bus(line, party="controller").subscribe(Code.STOP) as inbox:
            await Bus(line, party="planner").send("controller", Stop("loop"))
            async with asyncio.timeout(TIMEOUT_S):
                assert (await anext(inbox)).message == Stop("loop")


@contextlib.asynccontextmanager
async def _tcp_cable() -> AsyncIterator[int]:
    """A loopback TCP server that joins its first two clients back to back; yields its port."""
    ends: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
    both = asyncio.Event()

    async def pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while data := await reader.read(4096):
            writer.write(data)
            await writer.drain()

    async def joined(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        ends.append((reader, writer))
        if len(ends) == 2:
            both.set()
        await both.wait()
        other = ends[1 - ends.index((reader, writer))][1]
        with contextlib.suppress(ConnectionError):
            await pipe(reader, other)

    server = await asyncio.start_server(joined, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        for _, writer in ends:
            writer.close()
        server.close()
        await server.wait_closed()


async def test_socket_urls_across_a_tcp_cable() -> None:
    async with _tcp_cable() as port:
        url = f"socket://127.0.0.1:{port}"
        async with open_transport(url) as a, open_transport(f"{url}?baud=115200") as b:
            await _stop_and_all_clear(a, b)


@dataclasses.dataclass
class _Writer:
    """The connection `PortManager` answers on: anything with a thread-safe `write`."""

    conn: socket.socket

    def write(self, data: bytes) -> None:
        self.conn.sendall(data)


@contextlib.contextmanager
def _rfc2217_server() -> Iterator[int]:
    """An RFC 2217 port server on loopback (pyserial's `PortManager`) whose port is a
    `loop://`: what a client sends comes back to it.  Yields the TCP port."""
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.2)
    port = serial.serial_for_url("loop://", timeout=0.05)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            conn.settimeout(0.05)
            manager = serial.rfc2217.PortManager(port, _Writer(conn))
            up = threading.Thread(target=port_to_net, args=(conn, manager), daemon=True)
            up.start()
            with conn:
                while not stop.is_set():
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    if not data:
                        break
                    port.write(b"".join(manager.filter(data)))
            up.join(timeout=2)

    def port_to_net(conn: socket.socket, manager: serial.rfc2217.PortManager) -> None:
        with contextlib.suppress(OSError):
            while not stop.is_set():
                if data := port.read(port.in_waiting or 1):
                    conn.sendall(b"".join(manager.escape(data)))

    thread = threading.Thread(target=serve, name="rfc2217-server", daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1]
    finally:
        stop.set()
        thread.join(timeout=5)
        listener.close()
        port.close()


@pytest.mark.filterwarnings(  # pyserial 3.5's rfc2217 client, on Python 3.10 and later
    "ignore:setDaemon:DeprecationWarning", "ignore:setName:DeprecationWarning"
)
async def test_an_rfc2217_url_reaches_a_port_server() -> None:
    """pyserial's rfc2217 client takes no write timeout: the transport opens it without."""
    with _rfc2217_server() as tcp_port:
        async with open_transport(f"rfc2217://127.0.0.1:{tcp_port}?baud=9600") as line:
            async with Bus(line, party="controller").subscribe(Code.STOP) as inbox:
                await Bus(line, party="planner").send("controller", Stop("rfc2217"))
                async with asyncio.timeout(TIMEOUT_S):
                    assert (await anext(inbox)).message == Stop("rfc2217")
