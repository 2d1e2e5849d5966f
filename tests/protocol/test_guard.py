"""MessageGuard: a handler's exception on one message is counted and logged rate-limited,
and the inbox loop goes on with the next message."""

from __future__ import annotations

import asyncio
import logging

import pytest

from protocol.bus import Bus, MessageGuard
from protocol.codes import Code
from protocol.keys import Key
from protocol.messages import Stop
from protocol.transport.memory import MemoryTransport

TIMEOUT_S = 2.0


async def test_a_failing_handler_does_not_end_the_inbox_loop(
    caplog: pytest.LogCaptureFixture,
) -> None:
    handled: list[str] = []

    def handle(reason: str) -> None:
        if reason.startswith("bad"):
            raise ZeroDivisionError("a handler's bug")
        handled.append(reason)

    async with MemoryTransport("guard") as t:
        planner, controller = Bus(t, party="planner"), Bus(t, party="controller")
        async with controller.subscribe(Code.STOP, maxsize=64) as inbox:

            async def loop() -> None:
                async for env in inbox:
                    with controller.guard(env):
                        assert isinstance(env.message, Stop)
                        handle(env.message.reason)
                    if len(handled) == 2:
                        return

            with caplog.at_level(logging.ERROR, logger="protocol.bus"):
                for reason in ["first", *(f"bad {i}" for i in range(10)), "last"]:
                    await planner.send("controller", Stop(reason))
                async with asyncio.timeout(TIMEOUT_S):
                    await loop()
    assert handled == ["first", "last"]
    kind = "planner>controller:stop ZeroDivisionError"
    assert controller.guard.failures == {kind: 10}
    assert controller.stats.reasons == {"handler-error": 10}
    # logged at the 1st (with its traceback), 2nd, 4th and 8th failure: never a flood
    records = [r for r in caplog.records if r.name == "protocol.bus"]
    assert len(records) == 4 and records[0].exc_info is not None
    assert "failed 8 times" in records[-1].getMessage()


async def test_cancellation_passes_through_the_guard() -> None:
    guard = MessageGuard("test")
    key = Key("rm501", "planner", "controller", Code.STOP)

    inside = asyncio.Event()

    async def handler() -> None:
        with guard(key):
            inside.set()
            await asyncio.Event().wait()

    task = asyncio.create_task(handler(), name="guard.cancel")
    async with asyncio.timeout(5.0):
        await inside.wait()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert guard.failures == {}
