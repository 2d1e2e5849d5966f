"""Waiting in tests on a condition, never on the clock.

A test that sleeps "long enough for the bus to settle" fails on a loaded machine and
wastes time on an idle one.  Where there is an event or a queue to await, a test awaits
it inside `asyncio.timeout`; where there is only a state to look at (a process gone, a
counter reached, a subscriber matched), it polls that state with `wait_until`.
"""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Awaitable, Callable

POLL_S = 0.01
"""How often `wait_until` looks: short beside every deadline it is used with."""

DEFAULT_TIMEOUT_S = 10.0
"""Generous for a loaded 2-core machine; a condition that holds returns at once."""


async def wait_until(
    condition: Callable[[], bool | Awaitable[bool]],
    timeout_s: float = DEFAULT_TIMEOUT_S,
    *,
    what: str = "",
    poll_s: float = POLL_S,
) -> None:
    """Return as soon as `condition()` is true; fail if it is not within `timeout_s`.

    Args:
        condition: a plain or async predicate, called on the loop every `poll_s`.
        timeout_s: the deadline.
        what: what is awaited, for the failure message (default: the predicate's name).
        poll_s: how often to look (longer where a look is costly: a file, a browser).

    Raises:
        AssertionError: still false at the deadline (a test failure, not an error).
    """
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                result = condition()
                if inspect.isawaitable(result):
                    result = await result
                if result:
                    return
                await asyncio.sleep(poll_s)  # the one poll of the test suite
    except TimeoutError:
        raise AssertionError(
            f"not true within {timeout_s:g} s: {what or getattr(condition, '__name__', condition)}"
        ) from None
