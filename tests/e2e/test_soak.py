"""`workcell soak` on real processes: one run of the cell with every fault family injected.

The router and the four daemons are real processes (serial links on pty cables, since the
run has a serial-noise fault); the faults are real signals, busy processes and bit errors.
The test checks that the campaign measures: the report's structure, every fault injected
(killed daemons really died of SIGKILL and came back), each with its `safe_ms` entry.  It
does not judge the cell's safety yet (collisions, never-safe faults): the fixes land
separately, and this test is tightened after them.
"""

from __future__ import annotations

import pytest

from services.cellup.soak import campaign
from services.cellup.soakgen import FAULT_KINDS, KILL_TARGETS

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

RUN_KEYS = {
    "seed",
    "faults",
    "collisions",
    "phantoms",
    "false_stops",
    "tasks_done",
    "tasks_refused",
    "tasks_sent",
    "tasks_unanswered",
}
LINK_LOST = ("kill-sim", "kill-router")
"""Faults that cut a running controller off the arm: today's controller already stops the
arm after three failed bus cycles, so the measurement must give a number for one of them
at least.  Not for each: under load, a controller restarted just before (kill-controller)
may still be waiting for its first bus cycle when the sim dies, and then nothing stops
or reports anything — the campaign reports that as `null`, which is right."""


async def test_one_run_with_every_fault_family_reports_each_with_its_safe_time() -> None:
    report = await campaign(
        1, 5, FAULT_KINDS, duration_s=55.0, faults_per_run=len(FAULT_KINDS), say=lambda _: None
    )
    (run,) = report["runs"]
    assert RUN_KEYS <= set(run), sorted(run)
    assert run["serial_links"] and run["bits_flipped"] > 0
    assert run["observed"]["states"] > 0 and run["observed"]["probe_replies"] > 0
    faults = {f["kind"]: f for f in run["faults"]}
    assert sorted(faults) == sorted(FAULT_KINDS), run["faults"]
    for fault in faults.values():
        assert "error" not in fault, fault
        assert fault["t_s"] > 0 and fault["over_s"] >= 0, fault
        assert {"safe_ms", "recovered_s", "mode_before"} <= set(fault), fault
        if fault["safe_ms"] is not None:
            assert fault["safe_ms"] >= 0 and fault["safe_via"], fault
    assert any(faults[kind]["safe_ms"] is not None for kind in LINK_LOST), run["faults"]
    for kind, daemon in KILL_TARGETS.items():
        assert -9 in run["exits"][daemon], (kind, run["exits"])
    totals = report["totals"]
    assert totals["runs"] == 1 and totals["faults"] == len(FAULT_KINDS)
    assert set(totals["by_fault"]) == set(FAULT_KINDS)
    for key in ("collisions", "phantoms", "false_stops"):
        assert totals[key] == len(run[key])
