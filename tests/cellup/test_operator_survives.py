"""The operator of `workcell up` survives any message: what makes its console, recorder or
transfer monitor raise is counted once per kind and logged rate-limited, and the next
message is handled.  (Before issue 12 a MOTOR-CURRENTS with rate_hz 0 or a SIM-EVENT
nested 1,000 deep stopped the whole `workcell up`.)"""

from __future__ import annotations

import io
from pathlib import Path

from protocol.codes import Code
from protocol.keys import Key
from protocol.messages import CONTENT_TRAJECTORY, MotorCurrents, SimEvent
from protocol.transfer import Locus, LocusMove, TransferSender, encode_locus
from services.cellup.console import Console
from services.cellup.report import Recorder
from services.cellup.runner import Cell, CellOptions


def _cell() -> Cell:
    return Cell(CellOptions(scenario=Path("unused.toml")), Console(io.StringIO()))


def _nested(depth: int) -> dict[str, object]:
    tree: dict[str, object] = {"depth_mm": 1.0}
    for _ in range(depth):
        tree = {"a": tree}
    return tree


def test_a_message_the_handlers_choke_on_is_counted_and_the_next_one_handled() -> None:
    """Messages built in-process (no decode, so no bounds) reach the handlers' bugs."""
    cell = _cell()
    currents = Key("rm501", "sim", "planner", Code.MOTOR_CURRENTS)
    events = Key("rm501", "sim", "operator", Code.SIM_EVENT)
    for _ in range(3):
        cell._on_message(currents, MotorCurrents(1.0, 0.0, ((0.1, 0.2, 0.3),)))
    cell._on_message(events, SimEvent(1.0, "collision", _nested(1000)))
    cell._on_message(events, SimEvent(2.0, "collision", {"depth_mm": 3.0}))
    assert cell.guard.failures == {
        "sim>planner:motor-currents ZeroDivisionError": 3,
        "sim>operator:sim-event RecursionError": 1,
    }
    assert cell.recorder.collisions[-1] == {"t": 2.0, "depth_mm": 3.0, "source": "sim-event"}
    assert cell.report()["operator_handler_errors"] == cell.guard.failures


def test_a_forged_start_of_file_does_not_drop_the_locus_the_operator_follows() -> None:
    cell = _cell()
    locus = Locus(3, (LocusMove((0.0, 0.0, 180.0)), LocusMove((30.0, 10.0, 150.0))))
    planner = TransferSender().messages(CONTENT_TRAJECTORY, encode_locus(locus), chunk_bytes=16)
    forged = TransferSender().messages(CONTENT_TRAJECTORY, b"x", chunk_bytes=16)
    for i, msg in enumerate(planner):
        if i == 2:
            cell._on_message(Key("rm501", "operator", "controller", msg.code), forged[0])
        cell._on_message(Key("rm501", "planner", "controller", msg.code), msg)
    assert [m.path_deg for m in cell.recorder.history] == [((0.0, 0.0, 180.0), (30.0, 10.0, 150.0))]


def test_ground_truth_comes_from_the_sim_only() -> None:
    rec = Recorder()
    hit = {"obstacle": "can", "depth_mm": 2.0}
    for t, sender in ((1.0, "operator"), (2.0, "sim")):
        rec.offer(
            Key("rm501", sender, "operator", Code.SIM_EVENT), SimEvent(t, "collision", hit), t
        )
    assert rec.collisions == [{"t": 2.0, **hit, "source": "sim-event"}]
    assert rec.counts["operator>operator:sim-event"] == 1
