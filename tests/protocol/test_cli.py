"""`workcell router|send|watch` and the zenoh-cli decoder plugin: real processes, loopback, ptys."""

from __future__ import annotations

import asyncio
import signal
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest

from protocol.bus import Bus
from protocol.cli import message_from_json
from protocol.codec import encode
from protocol.codes import Code
from protocol.credentials import credentials_from, user_name, users_file
from protocol.errors import DecodeError
from protocol.messages import LutChange, MoveFlags, Stop
from protocol.transport.zenoh import ZenohTransport
from protocol.zenoh_cli_decoder import decode as plugin_decode
from tests.protocol.conftest import PtyCable
from tests.waiting import wait_until

BIN = Path(sys.executable).parent
WORKCELL = str(BIN / "workcell")
ZENOH = str(BIN / "zenoh")
TIMEOUT_S = 15.0
STOP_LINE = 'workcell/rm501/planner/controller/stop stop {"reason": "collision"}'

pytestmark = pytest.mark.slow


@asynccontextmanager
async def process(*argv: str) -> AsyncIterator[asyncio.subprocess.Process]:
    proc = await asyncio.create_subprocess_exec(
        *argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    try:
        yield proc
    finally:
        if proc.returncode is None:
            proc.terminate()
            async with asyncio.timeout(TIMEOUT_S):
                await proc.wait()


async def line_with(
    proc: asyncio.subprocess.Process, text: str, timeout_s: float = TIMEOUT_S
) -> str:
    """The first stdout line containing `text` (fails after `timeout_s`)."""
    assert proc.stdout is not None
    async with asyncio.timeout(timeout_s):
        while True:
            raw = await proc.stdout.readline()
            if not raw:
                err = await proc.stderr.read() if proc.stderr else b""
                raise AssertionError(f"process ended before {text!r}: {err.decode()[-2000:]}")
            line = raw.decode().rstrip("\n")
            if text in line:
                return line


async def run(*argv: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        *argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    async with asyncio.timeout(TIMEOUT_S):
        out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


def test_plugin_decoder_output() -> None:
    assert (
        plugin_decode("workcell/rm501/planner/controller/stop", encode(Stop("collision")))
        == STOP_LINE.split(" ", 1)[1]
    )
    line = plugin_decode(
        "workcell/rm501/planner/controller/lut-change", encode(LutChange(2, MoveFlags(0x81), 1))
    )
    assert line == 'lut-change {"move": 2, "flags": 129, "joint": 1, "gain": 1.0, "creep": 0.0}'
    assert plugin_decode("workcell/rm501/planner/controller/stop", b"\xc1").startswith(
        "<undecodable: not msgpack"
    )
    assert "where 'stop' was expected" in plugin_decode(
        "workcell/rm501/planner/controller/stop", encode(LutChange(2, MoveFlags(1), 1))
    )


def test_message_from_json() -> None:
    sof = message_from_json(
        Code.START_OF_FILE,
        '{"transfer_id": 1, "content": "blocked", "chunks": 0, '
        '"size": 0, "digest": {"hex": "00ff"}}',
    )
    assert sof.digest == b"\x00\xff"  # type: ignore[attr-defined]
    with pytest.raises(DecodeError, match="not valid JSON"):
        message_from_json(Code.STOP, "{reason")
    with pytest.raises(DecodeError, match="missing field"):
        message_from_json(Code.STOP, "{}")


async def test_router_send_and_both_subscribers_show_the_decoded_message(
    tcp_port: int, tmp_path: Path
) -> None:
    """`workcell router` (access control on), `workcell send` as the planner, `workcell watch`
    and the zenoh CLI as the observer (with the config `workcell acl --observer` writes)."""
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    observer_config = tmp_path / "observer.json5"
    code, _, err = await run(
        WORKCELL, "acl", "--observer", str(observer_config), "--connect", endpoint
    )
    assert code == 0, err
    assert observer_config.stat().st_mode & 0o777 == 0o600
    users = users_file("rm501")
    vision_login = credentials_from(users, user_name("rm501", "vision"))
    sim_login = credentials_from(users, user_name("rm501", "sim"))
    zenoh_cli = (ZENOH, "--config", str(observer_config), "subscribe", "-k", "workcell/rm501/**")
    async with process(WORKCELL, "router", "--listen", endpoint) as router:
        await line_with(router, "router listening")
        async with (
            ZenohTransport("client", connect=[endpoint], credentials=vision_login) as probe,
            ZenohTransport("client", connect=[endpoint], credentials=sim_login) as sim,
            process(*zenoh_cli, "--decoder", "workcell", "--line", "{key} {value}") as zsub,
        ):
            await wait_until(
                lambda: probe.matched("workcell/rm501/vision/planner/blocked"),
                TIMEOUT_S,
                what="zenoh-cli subscribed",
            )
            watch_argv = ("watch", "--connect", endpoint, "--mode", "client", "--count", "2")
            async with process(WORKCELL, *watch_argv, "--alive") as watch:
                await line_with(watch, "watching workcell/rm501/**")
                code, out, err = await run(
                    WORKCELL,
                    "send",
                    "planner",
                    "controller",
                    "stop",
                    "--json",
                    '{"reason": "collision"}',
                    "--connect",
                    endpoint,
                )
                assert code == 0, err
                assert (await line_with(zsub, "stop")) == STOP_LINE
                assert (await line_with(watch, "stop")) == STOP_LINE
                async with Bus(probe, party="vision").announce():
                    assert await line_with(watch, "alive/") == "workcell/rm501/alive/vision alive"
                assert await line_with(watch, "alive/") == "workcell/rm501/alive/vision gone"
                bad_version = b"\x81\xa1v\x07"
                await sim.publish("workcell/rm501/sim/vision/frame", bad_version)
                assert "<undecodable: schema version 7" in await line_with(
                    watch, "sim/vision/frame"
                )
                async with asyncio.timeout(TIMEOUT_S):
                    assert await watch.wait() == 0  # --count 2
        code, _, err = await run(  # a stranger cannot even join
            WORKCELL,
            "watch",
            "--connect",
            endpoint,
            "--mode",
            "client",
            "--no-auth",
            "--open-timeout",
            "0.5",
        )
        assert code == 1 and "without credentials" in err
        router.send_signal(signal.SIGTERM)
        async with asyncio.timeout(TIMEOUT_S):
            assert await router.wait() == 0


async def test_send_rejects_a_bad_payload_clearly() -> None:
    code, _, err = await run(
        WORKCELL, "send", "planner", "controller", "stop", "--json", '{"reason": 5}'
    )
    assert code == 2 and "stop.reason: expected a string, got int" in err


async def test_watch_and_send_over_a_pty_serial_pair(pty_cable: PtyCable) -> None:
    async with process(
        WORKCELL, "watch", "--transport", f"serial://{pty_cable.a_path}", "--count", "1"
    ) as watch:
        await line_with(watch, "watching workcell/rm501/**")
        code, _, err = await run(
            WORKCELL,
            "send",
            "controller",
            "vision",
            "robot-entering",
            "--json",
            '{"q_deg": [30, 10, 150]}',
            "--transport",
            f"serial://{pty_cable.b_path}",
        )
        assert code == 0, err
        line = await line_with(watch, "robot-entering")
        assert (
            line == "workcell/rm501/controller/vision/robot-entering "
            'robot-entering {"q_deg": [30.0, 10.0, 150.0]}'
        )
        async with asyncio.timeout(TIMEOUT_S):
            assert await watch.wait() == 0
