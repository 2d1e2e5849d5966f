"""The recorder turns a message sequence into the report's replans, moves and collisions."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

from protocol.codes import Code
from protocol.keys import Key
from protocol.messages import (
    EndOfFile,
    EnvironmentChanged,
    Message,
    MoveFlags,
    NewDemand,
    SimEvent,
    State,
    Task,
    ViaPoint,
)
from services.cellup.console import Console, describe
from services.cellup.report import Recorder
from sim.contacts import ContactFile, read_contacts

CELL = "rm501"


def k(sender: str, recipient: str, code: Code) -> Key:
    return Key(CELL, sender, recipient, code)


def state(t: float, path_id: int, mode: str = "following") -> State:
    return State(
        t=t,
        q_deg=(0.0, 0.0, 180.0),
        target_deg=(0.0, 0.0, 180.0),
        dacs=(128, 128, 128),
        mode=mode,
        path_id=path_id,
        move=0,
    )


def feed(rec: Recorder, items: list[tuple[Key, Message, float]]) -> None:
    for key, msg, rx_t in items:
        rec.offer(key, msg, rx_t)


def test_replan_latency_runs_from_the_camera_frame_to_the_controllers_new_path() -> None:
    rec = Recorder()
    via = MoveFlags.VITAL
    rec.locus(1, [(60.0, 5.0, 100.0), (150.0, 20.0, 120.0)], 99.9)
    feed(
        rec,
        [
            (k("controller", "planner", Code.STATE), state(99.0, 0, "idle-task"), 99.0),
            (
                k("controller", "planner", Code.NEW_DEMAND),
                NewDemand(1, 0, via, (30.0, 5.0, 100.0), 100.0),
                100.0,
            ),
            (k("controller", "planner", Code.STATE), state(100.01, 1), 100.01),
            (
                k("vision", "planner", Code.ENVIRONMENT_CHANGED),
                EnvironmentChanged(1, "appeared", 101.0),
                101.02,
            ),
            (
                k("vision", "controller", Code.ENVIRONMENT_CHANGED),
                EnvironmentChanged(1, "appeared", 101.0),
                101.02,
            ),
        ],
    )
    # The planner re-plans at once on the old world (path 2): not the answer to the obstacle.
    rec.locus(2, [(60.0, 5.0, 100.0), (150.0, 20.0, 120.0)], 101.025)
    feed(
        rec,
        [
            (k("controller", "planner", Code.STATE), state(101.026, 2), 101.026),
            (
                k("vision", "planner", Code.END_OF_FILE),
                EndOfFile(2),
                101.030,
            ),  # BLOCKED transfer complete
        ],
    )
    rec.locus(3, [(60.0, 5.0, 100.0), (90.0, 5.0, 100.0), (150.0, 20.0, 120.0)], 101.040)
    feed(
        rec,
        [
            (k("controller", "planner", Code.STATE), state(101.041, 2), 101.041),
            (k("controller", "planner", Code.STATE), state(101.045, 3), 101.045),
            (
                k("controller", "planner", Code.NEW_DEMAND),
                NewDemand(3, 0, via, (60.0, 5.0, 100.0), 101.05),
                101.05,
            ),
            (
                k("controller", "planner", Code.VIA_POINT),
                ViaPoint(3, 1, via, (90.0, 5.0, 100.0), 103.0),
                103.0,
            ),
            (
                k("controller", "planner", Code.VIA_POINT),
                ViaPoint(3, 2, via, (150.01, 20.0, 120.0), 106.05),
                106.05,
            ),
        ],
    )
    report = rec.report()
    assert len(report["replans"]) == 1, (
        "the copy of ENVIRONMENT-CHANGED to the controller is the same event"
    )
    replan = report["replans"][0]
    assert replan["new_path_id"] == 3 and replan["old_path_id"] == 1
    assert abs(replan["latency_ms"] - 45.0) < 1e-6
    assert abs(replan["eof_latency_ms"] - 40.0) < 1e-6
    moves = {m["path_id"]: m for m in report["moves"]}
    assert moves[1]["goal_reached"] is False and moves[1]["superseded_by"] == 2
    assert moves[3]["goal_reached"] is True and abs(moves[3]["duration_s"] - 5.0) < 1e-9
    assert abs(moves[3]["goal_error_deg"] - 0.01) < 1e-9
    assert report["collisions"] == []


def test_collisions_come_from_the_sims_ground_truth() -> None:
    rec = Recorder()
    rec.offer(
        k("sim", "operator", Code.SIM_EVENT), SimEvent(5.0, "obstacle-added", {"name": "can"}), 5.0
    )
    rec.offer(
        k("sim", "operator", Code.SIM_EVENT),
        SimEvent(6.0, "collision", {"obstacle": "can", "joint": 0}),
        6.0,
    )
    assert rec.report()["collisions"] == [
        {"t": 6.0, "obstacle": "can", "joint": 0, "source": "sim-event"}
    ]


async def test_a_contact_whose_sim_event_was_lost_is_kept_from_the_sims_contact_file(
    tmp_path: Path,
) -> None:
    """Two contacts, the second during a router outage: only the first came as a SIM-EVENT.
    The report takes the second from the sim's own file (written by the sim's writer),
    marked as such, once; the one heard is not counted twice."""
    heard = {"obstacle": "can", "q_deg": [90.0, 20.0, 150.0], "depth_mm": 0.3, "t_sim_s": 4.5}
    lost = {"obstacle": "post", "q_deg": [10.0, 0.0, 180.0], "depth_mm": 1.2, "t_sim_s": 9.25}
    path = tmp_path / "contacts.jsonl"
    contacts = await ContactFile.open(path, lambda t_sim_s: 1000.0 + t_sim_s)
    for detail in (heard, lost):
        await contacts.append(detail)
    await contacts.close()
    with path.open("a") as f:
        f.write('{"torn": ')  # a write cut short: skipped, not fatal
    rec = Recorder()
    rec.offer(k("sim", "operator", Code.SIM_EVENT), SimEvent(1004.5, "collision", heard), 1004.5)
    assert rec.reconcile(read_contacts(path)) == 1
    assert rec.reconcile(read_contacts(path)) == 0
    assert rec.report()["collisions"] == [
        {"t": 1004.5, **heard, "source": "sim-event"},
        {"t": 1009.25, **lost, "source": "contact-file"},
    ]


def test_watchdog_trips_and_the_controllers_counters_are_reported() -> None:
    rec = Recorder()
    trip = {"t_sim_s": 7.03, "dacs": [200, 128, 128], "zeroed": ["base"]}
    rec.offer(k("sim", "operator", Code.SIM_EVENT), SimEvent(7.03, "watchdog-tripped", trip), 7.1)
    rec.offer(k("controller", "planner", Code.STATE), state(1.0, 0), 1.0)  # an older sender
    assert rec.report()["controller_counters"] == {
        "missed_cycles": 0,
        "overruns": 0,
        "watchdog_trips": 0,
    }
    later = dataclasses.replace(state(2.0, 0), missed_cycles=4, overruns=2, watchdog_trips=1)
    rec.offer(k("controller", "planner", Code.STATE), later, 2.0)
    report = rec.report()
    assert report["watchdog_trips"] == [{"t": 7.03, **trip}]
    assert report["controller_counters"] == {"missed_cycles": 4, "overruns": 2, "watchdog_trips": 1}


def test_the_controllers_own_idle_task_is_not_a_move() -> None:
    rec = Recorder()
    rec.offer(
        k("controller", "planner", Code.NEW_DEMAND),
        NewDemand(0, 0, MoveFlags.VITAL, (30.0, 0.0, 180.0), 1.0),
        1.0,
    )
    assert rec.report()["moves"] == []


def test_console_prints_events_and_summarises_streams() -> None:
    out = io.StringIO()
    console = Console(out)
    console.event(
        k("vision", "planner", Code.ENVIRONMENT_CHANGED), EnvironmentChanged(3, "moved", 12.5)
    )
    for t in range(3):
        console.event(k("controller", "planner", Code.STATE), state(float(t), 4))
    text = out.getvalue()
    assert "vision → planner" in text and "environment-changed" in text and "reason=moved" in text
    assert text.count("state") == 1, "a STATE line only when mode or path changes"
    assert console.summarised["state"] == 2
    assert "flags=VITAL" in describe(
        k("controller", "planner", Code.VIA_POINT),
        ViaPoint(1, 0, MoveFlags.VITAL, (1.0, 2.0, 3.0), 0.0),
    )


def test_console_counts_move_markers_unless_asked_to_show_them() -> None:
    marker = NewDemand(1, 0, MoveFlags.VITAL, (10.0, 0.0, 170.0), 1.0)
    quiet_out, loud_out = io.StringIO(), io.StringIO()
    quiet, loud = Console(quiet_out), Console(loud_out, markers=True)
    for console in (quiet, loud):
        for _ in range(4):
            console.event(k("controller", "planner", Code.NEW_DEMAND), marker)
    assert "new-demand" not in quiet_out.getvalue() and quiet.summarised["new-demand"] == 4
    assert loud_out.getvalue().count("new-demand") == 1  # the same line thrice more: counted
    quiet.status({"planner"})
    assert "new-demand" in quiet_out.getvalue().splitlines()[-1]


def test_console_collapses_a_daemon_line_repeated_word_for_word() -> None:
    out = io.StringIO()
    console = Console(out)
    for ms in range(25):
        console.line("vision", f"2026-12-16 17:27:31,{ms:03d} INFO    x: the same thing")
    console.line("vision", "2026-12-16 17:27:32,000 INFO    x: something else")
    lines = out.getvalue().splitlines()
    assert len(lines) == 3
    assert "the same thing" in lines[0]
    assert "repeated 24 more times" in lines[1]
    assert "something else" in lines[2]


def test_a_restarted_planner_reusing_a_path_id_is_a_new_move() -> None:
    rec = Recorder()
    flags = MoveFlags.VITAL
    rec.locus(1, [(0.0, 0.0, 180.0), (30.0, 5.0, 100.0)], 1.0)
    rec.offer(
        k("controller", "planner", Code.NEW_DEMAND),
        NewDemand(1, 0, flags, (10.0, 0.0, 170.0), 1.0),
        1.0,
    )
    rec.locus(
        1, [(5.0, 0.0, 175.0), (150.0, 5.0, 100.0)], 9.0
    )  # the new planner counts from 1 again
    rec.offer(
        k("controller", "planner", Code.NEW_DEMAND),
        NewDemand(1, 0, flags, (9.0, 0.0, 170.0), 9.5),
        9.5,
    )
    rec.offer(
        k("controller", "planner", Code.VIA_POINT),
        ViaPoint(1, 1, flags, (150.0, 5.0, 100.0), 12.5),
        12.5,
    )
    first, second = rec.report()["moves"]
    assert first["goal_reached"] is False and first["goal_deg"] == (30.0, 5.0, 100.0)
    assert second["goal_reached"] is True and abs(second["duration_s"] - 3.0) < 1e-9


def test_a_change_before_any_task_is_answered_by_the_task_not_a_replan() -> None:
    rec = Recorder()
    rec.offer(
        k("vision", "planner", Code.ENVIRONMENT_CHANGED),
        EnvironmentChanged(1, "appeared", 5.0),
        5.1,
    )
    rec.offer(k("vision", "planner", Code.END_OF_FILE), EndOfFile(2), 5.2)
    rec.offer(k("operator", "planner", Code.TASK), Task(1, (150.0, 5.0, 100.0)), 20.0)
    rec.locus(1, [(0.0, 0.0, 180.0), (150.0, 5.0, 100.0)], 20.01)
    rec.offer(k("controller", "planner", Code.STATE), state(20.02, 1), 20.02)
    (replan,) = rec.report()["replans"]
    assert (
        replan["by_task"] is True and replan["latency_ms"] is None and replan["new_path_id"] is None
    )
