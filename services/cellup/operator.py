"""The cell's operator: plays a scenario's tasks to the planner, at their times.

One implementation for the operator inside `workcell up` (`Cell.run_tasks`) and for
`workcell operator`, the compose service that makes `docker compose up` run the
demonstration and not only calibrate and idle:

    workcell operator --scenario scenarios/demo_beer_can.toml --connect tcp/127.0.0.1:7447

Each `[[task]]` of the scenario is sent at its `at_s` (seconds from the start: the sim's
start inside `workcell up`; the operator's own start for `workcell operator`, which compose
starts with the daemons), but not before the controller has reported a configuration that
is not `calibrating` — the planner plans from the arm's position, unknown until then.  A
TASK the planner does not answer within `reply_timeout_s` is sent again (a planner
restarting, a link dropping: a repeat it did hear is planned again and its locus supersedes
the first).  `workcell operator` exits once every task has its TASK-RESULT (status 0; 1 if
the planner refused one).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable, Coroutine, Sequence
from contextlib import AbstractAsyncContextManager
from pathlib import Path
from typing import Any, Protocol

from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import ArmMode, Message, State, Task, TaskResult
from protocol.runtime import (
    Shutdown,
    add_bus_arguments,
    bus_config_from_args,
    configure_logging,
    open_bus,
    wait_for_signals,
)

log = logging.getLogger(__name__)

NOT_READY = ("", ArmMode.CALIBRATING.value)
"""Controller modes in which no task is sent: none reported yet, or calibrating."""


class Feed(Protocol):
    """What the operator watches: the cell's messages and the controller's mode."""

    @property
    def controller_mode(self) -> str:
        """The mode of the controller's last STATE ("" before the first)."""
        ...

    def messages(
        self, *codes: Code, maxsize: int = 1024
    ) -> AbstractAsyncContextManager[asyncio.Queue[Message]]:
        """A queue of every message with one of `codes` while the context is open."""
        ...

    async def wait_until(self, check: Callable[[], bool], timeout_s: float) -> None:
        """Return once `check()` holds (re-checked on every message); TimeoutError after."""
        ...


class Operator:
    """Sends tasks and waits for their TASK-RESULTs.

    Args:
        bus: the operator's session.
        feed: the cell's messages as the operator hears them.
        say: one line for the console.
    """

    def __init__(self, bus: Bus, feed: Feed, say: Callable[[str], None]) -> None:
        self.bus = bus
        self.feed = feed
        self.say = say

    async def send_task(self, task: Task) -> None:
        """Send one TASK to the planner."""
        self.say(f"task {task.task_id} → planner: goal {task.goal_deg} via {task.via_deg}")
        await self.bus.send("planner", task)

    async def request_task(
        self, task: Task, reply_timeout_s: float = 2.0, attempts: int = 5
    ) -> TaskResult:
        """Send TASK until the planner answers with its TASK-RESULT (see the module doc).

        Raises:
            TimeoutError: no answer to any of the `attempts`.
        """
        async with self.feed.messages(Code.TASK_RESULT) as results:
            for attempt in range(1, attempts + 1):
                await self.send_task(task)
                try:
                    async with asyncio.timeout(reply_timeout_s):
                        while True:
                            result = await results.get()
                            if isinstance(result, TaskResult) and result.task_id == task.task_id:
                                return result
                except TimeoutError:
                    log.warning(
                        "task %d: no TASK-RESULT (attempt %d of %d)",
                        task.task_id,
                        attempt,
                        attempts,
                    )
        raise TimeoutError(f"the planner did not answer task {task.task_id}")

    async def run_tasks(
        self, tasks: Sequence[tuple[float, Task]], t0: float, ready_timeout_s: float = 120.0
    ) -> list[TaskResult]:
        """Send each (at_s, task) at `t0 + at_s` (wall clock), once the controller is ready;
        the TASK-RESULTs in order."""
        results = []
        for at_s, task in sorted(tasks, key=lambda item: item[0]):
            await asyncio.sleep(max(0.0, t0 + at_s - time.time()))
            if self.feed.controller_mode in NOT_READY:
                self.say(f"task {task.task_id} waits for the controller's calibration")
                await self.feed.wait_until(
                    lambda: self.feed.controller_mode not in NOT_READY, ready_timeout_s
                )
            result = await self.request_task(task)
            verdict = "accepted" if result.ok else f"refused: {result.reason}"
            self.say(f"task {task.task_id} {verdict} ({result.plan_ms:.1f} ms)")
            results.append(result)
        return results


class MessageTaps:
    """Queues of the messages a party hears, each open while someone waits on it: `Feed`'s
    `messages` and `wait_until`, for `workcell up`'s Cell and for `BusFeed`."""

    def __init__(self) -> None:
        self._waiters: list[Callable[[Code, Message], None]] = []

    def offer(self, code: Code, msg: Message) -> None:
        """One message heard: into every open queue that wants its code (never blocks)."""
        for waiter in list(self._waiters):
            waiter(code, msg)

    @contextlib.asynccontextmanager
    async def messages(
        self, *codes: Code, maxsize: int = 1024
    ) -> AsyncIterator[asyncio.Queue[Message]]:
        """A queue of every message with one of `codes` while the context is open."""
        queue: asyncio.Queue[Message] = asyncio.Queue(maxsize)

        def offer(code: Code, msg: Message) -> None:
            if code in codes and not queue.full():
                queue.put_nowait(msg)

        self._waiters.append(offer)
        try:
            yield queue
        finally:
            self._waiters.remove(offer)

    async def wait_until(self, check: Callable[[], bool], timeout_s: float) -> None:
        """Return once `check()` holds, re-checked on every message; TimeoutError after."""
        async with asyncio.timeout(timeout_s), self.messages(*Code) as queue:
            while not check():
                await queue.get()


class BusFeed(MessageTaps):
    """`Feed` from the operator's own session (`workcell operator`): it hears every message
    of its cell (the access table's operator role)."""

    def __init__(self, bus: Bus) -> None:
        super().__init__()
        self.bus = bus
        self.controller_mode = ""

    async def run(self) -> None:
        """Hear the cell until cancelled."""
        async with self.bus.subscribe(sender="*", recipient="*", maxsize=4096) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    if isinstance(env.message, State) and env.key.sender == "controller":
                        self.controller_mode = env.message.mode
                    self.offer(env.key.code, env.message)


def build_parser() -> argparse.ArgumentParser:
    """The `workcell operator` options."""
    parser = argparse.ArgumentParser(prog="workcell operator", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenario", type=Path, required=True, help="the scenario whose tasks to play"
    )
    parser.add_argument(
        "--ready-timeout", type=float, default=120.0, help="longest wait for the controller (s)"
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    add_bus_arguments(parser)
    return parser


async def play(args: argparse.Namespace, tasks: Sequence[tuple[float, Task]]) -> list[TaskResult]:
    """Join the cell as the operator and play `tasks` from now."""
    t0 = time.time()
    async with open_bus(bus_config_from_args(args), "operator") as bus:
        feed = BusFeed(bus)
        operator = Operator(bus, feed, lambda text: log.info("%s", text))
        hearing = asyncio.create_task(feed.run(), name="operator.feed")
        try:
            return await operator.run_tasks(tasks, t0, args.ready_timeout)
        finally:
            hearing.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await hearing


def main(argv: list[str]) -> int:
    """Entry point of `workcell operator`."""
    from sim.scenario import load_scenario  # the operator reads the scenario file, as the sim does

    args = build_parser().parse_args(argv[1:])
    configure_logging(args.verbose)
    tasks = load_scenario(args.scenario).task_messages
    if not tasks:
        log.warning("scenario %s has no [[task]]: nothing to play", args.scenario)
        return 0
    try:
        results = asyncio.run(_until_signalled(play(args, tasks)))
    except Shutdown:
        log.info("operator stopped before every task was answered")
        return 0
    refused = sum(not r.ok for r in results)
    log.info("every task answered: %d accepted, %d refused", len(results) - refused, refused)
    return 1 if refused else 0


async def _until_signalled(work: Coroutine[Any, Any, list[TaskResult]]) -> list[TaskResult]:
    """`work`'s result, or Shutdown on SIGINT/SIGTERM first (`work` is then cancelled)."""
    signals = asyncio.create_task(wait_for_signals(), name="operator.signals")
    playing = asyncio.create_task(work, name="operator.play")
    try:
        await asyncio.wait({signals, playing}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (signals, playing):
            task.cancel()
        await asyncio.gather(signals, playing, return_exceptions=True)
    if playing.cancelled():
        signals.result()  # raises Shutdown
    return playing.result()
