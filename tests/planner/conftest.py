"""Planner fixtures: a view of the daemon's own state, to wait on instead of the clock."""

from __future__ import annotations

from typing import Any

import pytest

from services.planner import app
from services.planner.overseer import Overseer


@pytest.fixture
def overseers(monkeypatch: pytest.MonkeyPatch) -> list[Overseer]:
    """Every `Overseer` the test's `app.run` builds, in order.

    A test that starts the daemon in-process waits on what the daemon has taken in (its
    `stats`, `current_deg`) with `tests.waiting.wait_until`: messages sent on different
    sessions arrive in no set order, and no fixed time is long enough on a loaded machine.
    """
    built: list[Overseer] = []

    class Recorded(Overseer):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            built.append(self)

    monkeypatch.setattr(app, "Overseer", Recorded)
    return built
