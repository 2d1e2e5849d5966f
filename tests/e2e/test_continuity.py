"""Continuity across faults, on real processes and a real router: a planner
killed and restarted by the supervisor hears the world before it plans, the cell re-syncs
after a router outage and takes tasks again, and a contact whose SIM-EVENT was lost in a
router outage still reaches the report (the sim's own contact file).
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from pathlib import Path

import pytest

from cell.obstacles import Cylinder
from protocol.messages import Task
from services.cellup.commands import DAEMONS
from services.cellup.runner import STATE_KEY, WORLD_KEY, Cell, CellOptions
from sim.contacts import read_contacts
from tests.e2e.conftest import FAST_START, HERE, path_clearance_mm, until
from tests.waiting import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]

CAN_ON_THE_BENCH = HERE / "can_on_the_bench.toml"
RAM = HERE / "ram.toml"
CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="beer-can")
TASK = Task(1, goal_deg=(150.0, 5.0, 100.0), via_deg=((30.0, 5.0, 100.0),), vital=(True, True))
"""The §6.6 task: its direct path runs through the can."""


async def test_a_restarted_planner_hears_the_world_before_it_plans() -> None:
    """Vision sent the can once, at its start.  The planner is killed (-9) and restarted by
    the supervisor; the new one must not plan through the can it has not been told about."""
    options = CellOptions(scenario=CAN_ON_THE_BENCH, extra=FAST_START, cell="e2e-world")
    async with Cell(options) as cell:
        worlds = cell.recorder.counts[WORLD_KEY]
        cell.kill("planner", signal.SIGKILL)  # a crash: the supervisor restarts it
        await cell.wait_alive(["planner"], 10, up=False)
        await cell.wait_alive(["planner"], 30)
        await until(
            cell,
            lambda: cell.recorder.counts.get(WORLD_KEY, 0) > worlds,
            15,
            "vision's world re-sent to the new planner",
        )
        states = cell.recorder.counts[STATE_KEY]  # the new planner learns the arm from these
        await until(cell, lambda: cell.recorder.counts[STATE_KEY] >= states + 2, 10, "two STATEs")
        result = await cell.request_task(TASK)
        assert result.ok, result.reason
        assert path_clearance_mm(result.path_deg, [CAN]) > 0.0, result.path_deg
    report = cell.report()
    assert report["collisions"] == [], report["collisions"]
    (restart,) = report["restarts"]["planner"]
    assert restart["status"] == -signal.SIGKILL and restart["delay_s"] == 0.5


async def test_after_a_router_outage_the_world_is_re_sent_and_tasks_go_on() -> None:
    """The arm rests (no idle task: a drive left on while the router is down would carry it
    anywhere); the router dies and comes back.  Every party reconnects, vision re-sends the
    world (the planner lost vision, so it would refuse tasks otherwise), and a task is
    planned around the can again."""
    extra = {"controller": [*FAST_START["controller"], "--no-idle"]}
    options = CellOptions(scenario=CAN_ON_THE_BENCH, extra=extra, cell="e2e-router")
    async with Cell(options) as cell:
        cell.kill("router", signal.SIGKILL, restart=False)  # the test restarts it itself
        await cell.wait_alive(DAEMONS, 10, up=False)
        await cell.start_router()
        await cell.wait_alive(DAEMONS, 45)
        states = cell.recorder.counts[STATE_KEY]
        await until(cell, lambda: cell.recorder.counts[STATE_KEY] >= states + 2, 10, "two STATEs")
        # The planner lost vision in the outage: it plans only once vision has re-sent its
        # world (asked for by WORLD-REQUEST).  The cell's own session may come back after
        # that exchange, so the proof is the planner's answer, not a transfer seen here.
        async with asyncio.timeout(20):
            while not (result := await cell.request_task(TASK)).ok:
                assert "vision" in result.reason, result.reason  # refused only for the world
                seen = cell.recorder.counts.get(WORLD_KEY, 0)
                with contextlib.suppress(TimeoutError):  # a re-sent world, or ask again in 1 s
                    await cell.wait_until(lambda n=seen: cell.recorder.counts[WORLD_KEY] > n, 1.0)
        assert path_clearance_mm(result.path_deg, [CAN]) > 0.0, result.path_deg
        for name in DAEMONS:
            assert cell.supervisor.children[name].exits == [], f"{name} died in the outage"
    assert cell.report()["collisions"] == []


async def test_a_contact_during_a_router_outage_is_kept_in_the_report(tmp_path: Path) -> None:
    """The ram hits the arm every 2.5 s.  With the router down, the contact's SIM-EVENT is
    lost; the sim's contact file has it, and the report takes it from there."""
    contacts = tmp_path / "contacts.jsonl"
    options = CellOptions(scenario=RAM, extra=FAST_START, cell="e2e-outage", contacts_file=contacts)
    async with Cell(options) as cell:
        assert cell.contacts_file == contacts
        written = len(await asyncio.to_thread(read_contacts, cell.contacts_file))
        cell.kill("router", signal.SIGKILL, restart=False)  # the test restarts it itself
        await cell.wait_alive(DAEMONS, 10, up=False)

        async def contact_recorded() -> bool:  # the sim's own record of a contact in the outage
            return len(await asyncio.to_thread(read_contacts, contacts)) > written

        await wait_until(contact_recorded, 45, poll_s=0.1)  # a file: no event to wait on
        await cell.start_router()
        await cell.wait_alive(DAEMONS, 45)
    collisions = cell.report()["collisions"]
    assert any(c["source"] == "contact-file" for c in collisions), collisions
    assert {c["obstacle"] for c in collisions} == {"ram"}
    assert len(collisions) == len(read_contacts(contacts))  # each contact once, heard or not
