"""`workcell soak`: the run generator and the judge, on plain data (no processes).

The generator is checked against the sim's own reading of the scenario it writes
(`sim.scenario.load_scenario`, `Scenario.obstacles_at`), so a valid-looking plan that the
sim would play differently fails here.  The judge is fed message sequences as the
campaign records them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.camera import CameraCalibration
from cell.collision import bench_clearance_mm, clearance_mm
from cell.robot import in_limits
from protocol.messages import Collision, SimEvent, State, Stop, Task, TaskResult
from services.cellup.soak import main as soak_main
from services.cellup.soakgen import (
    CLEAR_MM,
    FAULT_GAP_S,
    FAULT_KINDS,
    FIELD_MARGIN_MM,
    FIRST_FAULT_S,
    TAIL_S,
    Template,
    generate_run,
    load_templates,
    protected_configurations,
)
from services.cellup.soakreport import (
    PHANTOM_MM,
    FaultRecord,
    SoakObserver,
    format_table,
    parse_sim_line,
    parse_vision_line,
    totals,
)
from sim.scenario import Scenario, load_scenario, parse_scenario

T0 = 1_000_000.0
SEEDS = range(12)


def _scenario(tmp_path: Path, seed: int, **kwargs: Any) -> tuple[Any, Scenario]:
    plan = generate_run(seed, **kwargs)
    path = tmp_path / f"soak-{seed}.toml"
    path.write_text(plan.scenario_toml())
    return plan, load_scenario(path)


# -- the generator ---------------------------------------------------------------------


def test_a_seed_gives_the_same_run_and_another_seed_another() -> None:
    assert generate_run(7) == generate_run(7)
    assert generate_run(7).scenario_toml() == generate_run(7).scenario_toml()
    assert generate_run(7).scenario_toml() != generate_run(8).scenario_toml()


@pytest.mark.parametrize("seed", SEEDS)
def test_obstacles_are_templates_in_the_field_and_clear_of_what_the_cell_must_reach(
    tmp_path: Path, seed: int
) -> None:
    plan, scenario = _scenario(tmp_path, seed)
    assert 1 <= len(plan.placements) <= 3
    dims = {t.dims_mm[:2] for t in load_templates()}
    x0, x1, y0, y1 = CameraCalibration().bounds_mm
    protected = protected_configurations()
    goals = np.array(
        [t.goal_deg for t in plan.tasks]
        + [v for t in plan.tasks for v in t.via_deg]
        + list(plan.recovery_goals)
    )
    # wherever the sim has them, at any time of the run (glides included)
    for t_s in np.arange(0.0, plan.duration_s, 0.25):
        bench = scenario.obstacles_at(float(t_s))
        for obstacle in bench:
            fp = obstacle.footprint_xy()
            assert fp[:, 0].min() >= x0 + FIELD_MARGIN_MM - 1e-6
            assert fp[:, 0].max() <= x1 - FIELD_MARGIN_MM + 1e-6
            assert fp[:, 1].min() >= y0 + FIELD_MARGIN_MM - 1e-6
            assert fp[:, 1].max() <= y1 - FIELD_MARGIN_MM + 1e-6
        if bench:
            assert clearance_mm(protected, bench).min() >= CLEAR_MM - 0.5, t_s
            if len(goals):
                assert clearance_mm(goals, bench).min() >= CLEAR_MM - 0.5, t_s
    for p in plan.placements:
        size = p.table.get("size", [p.table.get("diameter"), p.table.get("height")])
        assert (float(size[0]), float(size[1])) in dims, p.table


@pytest.mark.parametrize("seed", SEEDS)
def test_tasks_are_within_the_limits_and_above_the_bench(tmp_path: Path, seed: int) -> None:
    plan, scenario = _scenario(tmp_path, seed)
    assert plan.tasks
    messages = scenario.task_messages
    assert [m.goal_deg for _, m in messages] == [t.goal_deg for t in plan.tasks]
    for _, task in messages:
        q = np.array([*task.via_deg, task.goal_deg])
        assert in_limits(q).all()
        assert bench_clearance_mm(q).min() >= CLEAR_MM
    assert [at for at, _ in messages] == sorted(at for at, _ in messages)
    assert len(plan.recovery_goals) == len(plan.faults)
    recovery = np.array(plan.recovery_goals)
    assert in_limits(recovery).all() and bench_clearance_mm(recovery).min() >= CLEAR_MM


@pytest.mark.parametrize("seed", SEEDS)
def test_faults_come_from_the_list_apart_and_inside_the_run(seed: int) -> None:
    kinds = ("kill-planner", "g64-drop", "cpu-load")
    plan = generate_run(seed, faults=kinds, duration_s=40.0)
    assert 1 <= len(plan.faults) <= 3
    assert {f.kind for f in plan.faults} <= set(kinds)
    assert len({f.kind for f in plan.faults}) == len(plan.faults)
    times = [f.t_s for f in plan.faults]
    assert times == sorted(times)
    assert all(b - a >= FAULT_GAP_S - 0.01 for a, b in zip(times, times[1:], strict=False))
    assert FIRST_FAULT_S <= times[0] and times[-1] <= 40.0 - TAIL_S
    for f in plan.faults:
        if f.kind == "kill-planner":
            assert 0.5 <= f.down_s <= 3.0
        elif f.kind == "g64-drop":
            assert 100.0 <= f.pause_ms <= 300.0
        else:
            assert 2.0 <= f.window_s <= 6.0


def test_every_fault_in_one_run_and_serial_links_only_for_serial_noise() -> None:
    plan = generate_run(3, duration_s=60.0, faults_per_run=len(FAULT_KINDS))
    assert sorted(f.kind for f in plan.faults) == sorted(FAULT_KINDS)
    assert plan.serial_links
    assert not generate_run(3, faults=("kill-sim",)).serial_links


def test_bad_faults_and_too_short_runs_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown fault"):
        generate_run(1, faults=("kill-everything",))
    with pytest.raises(ValueError, match="at least"):
        generate_run(1, duration_s=20.0, faults_per_run=4)
    assert soak_main(["soak", "--faults", "kill-everything", "--runs", "1"]) == 2
    for duration_s in (0.0, 1.5, float("nan"), FIRST_FAULT_S + TAIL_S - 0.1):
        with pytest.raises(ValueError, match="a run needs at least"):
            generate_run(1, duration_s=duration_s)
    assert soak_main(["soak", "--duration", "0", "--runs", "1"]) == 2
    for bad in (["--runs", "0"], ["--faults-per-run", "-1"]):
        with pytest.raises(SystemExit):
            soak_main(["soak", *bad])


# -- the judge ---------------------------------------------------------------------------


def state(
    t: float,
    mode: str = "following",
    q: tuple[float, float, float] = (0.0, 0.0, 180.0),
    dacs: tuple[int, int, int] = (140, 120, 128),
) -> State:
    return State(t, q, q, dacs, mode, 1, 0)


def moving_states(t_from: float, t_to: float, mode: str = "following") -> list[State]:
    """STATEs at 15 Hz with the base turning."""
    ts = np.arange(t_from, t_to, 1 / 15)
    return [state(float(t), mode, (float(10 * (t - t_from)), 0.0, 180.0)) for t in ts]


def feed(observer: SoakObserver, msgs: list[Any]) -> None:
    for msg in sorted(msgs, key=lambda m: m.t if hasattr(m, "t") else 0.0):
        observer.offer(msg, msg.t if hasattr(msg, "t") else T0)


def test_safe_ms_is_the_first_safe_state_after_the_fault_and_recovery_the_next_motion() -> None:
    obs = SoakObserver()
    feed(obs, moving_states(T0, T0 + 5.0))
    feed(obs, [state(T0 + 5.0 + k / 15, "holding") for k in range(30)])
    feed(obs, moving_states(T0 + 7.0, T0 + 9.0))
    obs.fault(FaultRecord("kill-planner", T0 + 4.98, T0 + 6.5))
    (fault,) = obs.judge_faults(T0, T0 + 10.0)
    assert fault["safe_ms"] == pytest.approx(20.0, abs=0.1)
    assert fault["safe_via"] == "state:holding"
    assert fault["t_s"] == pytest.approx(4.98)
    # the hold lasts past the restart (6.5 s); the arm moves again at 7 s (+1 STATE)
    assert fault["recovered_s"] == pytest.approx(7.0 + 1 / 15 - 4.98, abs=1e-3)
    assert fault["recovered_via"] == "moving:following"


def test_zero_drive_from_the_sim_probe_or_the_controller_log_counts_as_safe() -> None:
    obs = SoakObserver()
    feed(obs, moving_states(T0, T0 + 3.0))
    obs.fault(FaultRecord("kill-controller", T0 + 1.0, T0 + 2.0))
    # the probe: a reply asked before the fault; then the DACs frozen at drive with one
    # blip at 0x80 (not a state), then at 0x80 from 1.5 s
    obs.probe(T0 + 0.99, T0 + 1.001, (0x80, 0x80, 0x80))
    for k in range(100):
        t = T0 + 1.0 + 0.02 * k
        zero = t >= T0 + 1.5 or abs(t - (T0 + 1.2)) < 0.001
        obs.probe(t, t + 0.002, (0x80, 0x80, 0x80) if zero else (200, 90, 128))
    (fault,) = obs.judge_faults(T0, T0 + 3.0)
    assert fault["safe_via"] == "probe:dacs"
    assert fault["safe_ms"] == pytest.approx(502.0, abs=0.1)
    obs.line("controller", "2026 WARNING services.controller.supervisor: arm stopped: x", T0 + 1.3)
    (fault,) = obs.judge_faults(T0, T0 + 3.0)
    assert (fault["safe_via"], fault["safe_ms"]) == ("log:arm stopped", pytest.approx(300.0))


def test_a_fault_never_made_safe_has_no_safe_ms_and_its_window_ends_at_the_next_fault() -> None:
    obs = SoakObserver()
    feed(obs, moving_states(T0, T0 + 10.0, "idle-task"))
    feed(obs, [state(T0 + 10.0, "stopped")])
    obs.fault(FaultRecord("kill-vision", T0 + 2.0, T0 + 3.0))
    obs.fault(FaultRecord("cpu-load", T0 + 9.0, T0 + 9.5))
    first, second = obs.judge_faults(T0, T0 + 11.0)
    assert first["safe_ms"] is None and first["safe_via"] is None
    assert first["recovered_s"] == pytest.approx(1.0, abs=0.07)  # the swing went on
    assert second["safe_ms"] == pytest.approx(1000.0, abs=0.1)
    assert second["recovered_s"] is None  # stopped to the end


def sim_event(t: float, kind: str, name: str, xy: tuple[float, float], **extra: Any) -> SimEvent:
    obstacle = {"type": "cylinder", "centre_mm": list(xy), "diameter_mm": 60.0}
    return SimEvent(t, kind, {"name": name, "t_sim_s": 0.0, "obstacle": obstacle, **extra})


def test_vision_objects_far_from_every_sim_obstacle_are_phantoms_once() -> None:
    obs = SoakObserver()
    feed(
        obs,
        [
            sim_event(T0 + 1.0, "obstacle-added", "can", (0.0, 300.0)),
            # glides from (0, 300) to (100, 300) over 2 s
            sim_event(
                T0 + 5.0,
                "obstacle-moved",
                "can",
                (100.0, 300.0),
                by_mm=[100.0, 0.0],
                duration_s=2.0,
            ),
        ],
    )
    line = "2026 INFO    services.vision.app: environment changed ({}): {}"
    obs.line("vision", line.format("appeared", "beer can upright@(2,305)"), T0 + 1.3)
    obs.line(
        "vision", line.format("moved", "beer can upright@(50,300), unknown@(-150,250)"), T0 + 6.1
    )
    obs.line(
        "vision", line.format("moved", "beer can upright@(100,300), unknown@(-150,250)"), T0 + 7.5
    )
    obs.line("vision", line.format("removed", "bench empty"), T0 + 8.0)
    phantoms = obs.judge_phantoms(T0)
    assert [(p["name"], p["centre_mm"], p["t_s"]) for p in phantoms] == [
        ("unknown", [-150.0, 250.0], pytest.approx(6.1))
    ]
    assert phantoms[0]["nearest_sim_mm"] > PHANTOM_MM


def test_a_killed_sim_takes_its_bench_with_it() -> None:
    obs = SoakObserver()
    feed(obs, [sim_event(T0 + 1.0, "obstacle-added", "can", (0.0, 300.0))])
    obs.fault(FaultRecord("kill-sim", T0 + 3.0, T0 + 4.0))
    line = "x services.vision.app: environment changed (appeared): beer can upright@(0,300)"
    obs.line("vision", line, T0 + 2.0)
    obs.line("vision", line.replace("appeared", "moved"), T0 + 5.0)
    assert [p["t_s"] for p in obs.judge_phantoms(T0)] == [pytest.approx(5.0)]


def test_stops_without_a_sim_contact_are_false_and_contacts_say_whether_it_was_pushed() -> None:
    obs = SoakObserver()
    feed(
        obs,
        [
            sim_event(T0, "obstacle-added", "can", (0.0, 300.0)),
            sim_event(
                T0 + 4.0, "obstacle-moved", "can", (50.0, 300.0), by_mm=[50.0, 0.0], duration_s=1.0
            ),
            SimEvent(T0 + 2.0, "collision", {"obstacle": "bench", "depth_mm": 1.0}),
            SimEvent(T0 + 4.5, "collision", {"obstacle": "can", "depth_mm": 2.0}),
            Collision("controller", 0, (0.0, 0.0, 180.0), T0 + 2.3, "jammed"),
            Collision("controller", 1, (0.0, 0.0, 180.0), T0 + 9.0, "jammed"),
        ],
    )
    obs.offer(Stop("peak"), T0 + 12.0)
    obs.fault(FaultRecord("g64-drop", T0 + 1.5, T0 + 1.7))
    false = obs.judge_false_stops(T0)
    assert [(s["source"], s["t_s"]) for s in false] == [
        ("collision/controller", pytest.approx(9.0)),
        ("stop", pytest.approx(12.0)),
    ]
    bench, can = obs.judge_collisions(T0)
    assert not bench["obstacle_moving"] and can["obstacle_moving"]
    assert bench["after_fault"] == {"kind": "g64-drop", "t_s": 1.5, "since_s": 0.5}


def test_tasks_done_refused_and_unanswered() -> None:
    obs = SoakObserver()
    goal = (40.0, 10.0, 150.0)
    tasks = [Task(1, goal), Task(2, (90.0, 20.0, 120.0)), Task(3, goal), Task(4, goal)]
    obs.offer(TaskResult(1, True), T0 + 1.0)
    obs.offer(TaskResult(2, False, "goal blocked"), T0 + 2.0)
    obs.offer(TaskResult(3, True), T0 + 6.0)  # accepted, but the arm was at the goal before
    feed(obs, [state(T0 + 4.0, "following", (40.2, 10.1, 149.5))])
    counts = obs.judge_tasks([(T0 + k, t) for k, t in enumerate(tasks)])
    assert counts == {"tasks_sent": 4, "tasks_done": 1, "tasks_refused": 1, "tasks_unanswered": 1}


def test_parse_vision_line() -> None:
    text = "… environment changed (moved): matchbox on its side@(159,240), unknown@(-3,401)"
    assert parse_vision_line(text) == (
        "moved",
        [("matchbox on its side", 159.0, 240.0), ("unknown", -3.0, 401.0)],
    )
    assert parse_vision_line("… environment changed (removed): bench empty") == ("removed", [])
    assert parse_vision_line("… transfer 3 to the planner: 0 bytes") is None


def test_totals_and_the_table() -> None:
    obs = SoakObserver()
    feed(obs, moving_states(T0, T0 + 4.0))
    feed(obs, [state(T0 + 4.0, "stopped")])
    feed(obs, [SimEvent(T0 + 3.0, "collision", {"obstacle": "can"})])
    obs.fault(FaultRecord("kill-sim", T0 + 3.9, T0 + 5.0, {"down_s": 1.1}))
    run = obs.report(11, T0, T0 + 6.0, [])
    other = dataclasses.replace(FaultRecord("kill-sim", T0 + 1.0, T0 + 2.0))
    obs2 = SoakObserver()
    obs2.fault(other)
    runs = [run, obs2.report(12, T0, T0 + 3.0, [])]
    t = totals(runs)
    assert (t["runs"], t["faults"], t["collisions"], t["phantoms"]) == (2, 2, 1, 0)
    assert t["by_fault"]["kill-sim"]["count"] == 2
    assert t["by_fault"]["kill-sim"]["never_safe"] == 1
    assert t["by_fault"]["kill-sim"]["safe_ms_max"] == pytest.approx(100.0, abs=0.1)
    assert run["faults"][0]["down_s"] == 1.1
    table = format_table({"runs": runs, "totals": t})
    assert "kill-sim" in table and "never" in table and "    11" in table


def test_a_tall_obstacle_is_kept_off_the_idle_swing_and_the_start() -> None:
    """A 400 mm tower reaches above the arm's idle swing (the templates barely do): every
    placement drawn must still keep CLEAR_MM from the swing and the start."""
    tower = Template("tower", "cylinder", (60.0, 400.0, 0.0))
    protected = protected_configurations()
    for seed in range(40):
        plan = generate_run(seed, faults=("cpu-load",), templates=(tower,))
        assert clearance_mm(protected, plan.obstacles).min() >= CLEAR_MM, seed


def test_bench_events_lost_with_the_router_are_read_from_the_sims_log() -> None:
    """The sim logs every bench event on its pipe; where no SIM-EVENT came (the router was
    down), the logged one counts, with the scenario's geometry; a contact only the sim's
    contact file had is counted as unseen, in time order with the others."""
    scenario = parse_scenario(
        {
            "obstacle": [
                {
                    "shape": "box",
                    "name": "cube",
                    "centre": [100.0, 300.0],
                    "size": [70.0, 70.0, 70.0],
                }
            ],
            "event": [
                {
                    "t_s": 2.0,
                    "add": {
                        "shape": "cylinder",
                        "name": "can",
                        "centre": [0.0, 250.0],
                        "diameter": 60.0,
                        "height": 140.0,
                    },
                },
                {"t_s": 4.0, "move": "can", "by_mm": [-80.0, 0.0], "duration_s": 2.0},
            ],
        }
    )
    obs = SoakObserver(scenario)
    feed(obs, [sim_event(T0, "obstacle-added", "cube", (100.0, 300.0))])
    sim = "2026 INFO    sim.daemon: "
    obs.line("sim", sim + "t=2.000 s: can held: the arm is in the way", T0 + 2.0)
    obs.line("sim", sim + "t=3.100 s: can put down, the arm is clear", T0 + 3.1)
    obs.line("sim", sim + "t=4.000 s: move can", T0 + 4.0)
    # the SIM-EVENT of the move did arrive: the logged one is not used twice
    feed(
        obs,
        [
            sim_event(
                T0 + 4.01,
                "obstacle-moved",
                "can",
                (-80.0, 250.0),
                by_mm=[-80.0, 0.0],
                duration_s=2.0,
            )
        ],
    )
    feed(obs, [SimEvent(T0 + 5.0, "collision", {"obstacle": "can"})])
    obs.contacts_from_file([{"t": T0 + 3.2, "obstacle": "cube", "source": "contact-file"}])
    line = "x services.vision.app: environment changed (appeared): cube@(100,300), can@({},250)"
    obs.line("vision", line.format(0), T0 + 3.5)  # only the log knows the can is down
    obs.line("vision", line.format(-40), T0 + 5.0)  # half-way along the glide
    assert obs.judge_phantoms(T0) == []
    truth = obs.reconciled_truth()
    assert [k for _, k, d in truth.events if d.get("name") == "can"] == [
        "obstacle-moved",
        "obstacle-added",
    ]
    report = obs.report(1, T0, T0 + 10.0, [])
    assert report["collisions_unseen"] == 1
    assert [c["obstacle"] for c in report["collisions"]] == ["cube", "can"]
    assert parse_sim_line(sim + "t=1.000 s: remove can", scenario) == (
        "obstacle-removed",
        {"name": "can"},
    )


def test_the_controllers_own_stops_outside_every_fault_are_listed() -> None:
    obs = SoakObserver()
    ctl = "2026 WARNING services.controller.supervisor: "
    obs.fault(FaultRecord("kill-router", T0 + 10.0, T0 + 11.0))
    obs.line("controller", ctl + "arm stopped: stop: G64 link failing: no answer", T0 + 5.0)
    obs.line("controller", ctl + "arm stopped: stop: G64 link failing: no answer", T0 + 10.2)
    obs.line("controller", ctl + "holding at (1, 2, 3): planner gone", T0 + 20.0)
    assert obs.judge_stops_without_fault(T0) == [
        {"t_s": 5.0, "text": "arm stopped: stop: G64 link failing: no answer"}
    ]


def test_a_stop_long_after_a_short_fault_is_not_its_safe_state() -> None:
    obs = SoakObserver()
    feed(obs, moving_states(T0, T0 + 6.0))
    feed(obs, [state(T0 + 6.0, "stopped")])
    obs.fault(FaultRecord("g64-drop", T0 + 1.0, T0 + 1.2))
    (fault,) = obs.judge_faults(T0, T0 + 10.0)
    assert fault["safe_ms"] is None  # 4.8 s after the drop was over: not its doing


def test_the_drive_watchdog_tripping_is_safe_evidence() -> None:
    """A dead controller's drive is cut by the sim's watchdog: its SIM-EVENT or its log line."""
    obs = SoakObserver()
    feed(obs, moving_states(T0, T0 + 1.0))
    obs.fault(FaultRecord("kill-controller", T0 + 1.0, T0 + 2.5))
    obs.line("sim", "x sim.registers: t=9.1 s: drive watchdog tripped, no DAC write", T0 + 1.05)
    feed(obs, [SimEvent(T0 + 1.04, "watchdog-tripped", {"t_sim_s": 9.1})])
    (fault,) = obs.judge_faults(T0, T0 + 5.0)
    assert (fault["safe_via"], fault["safe_ms"]) == ("sim:watchdog-tripped", pytest.approx(40.0))
    assert obs.truth.events == []  # not a bench event


def test_a_part_of_a_long_obstacle_is_no_phantom_though_far_from_its_centre() -> None:
    """A lying can (140 × 60 mm): the part the arm leaves in view is a real object 60 mm from
    the can's centre, on its footprint; the same distance from an upright can is a phantom."""
    scenario = parse_scenario(
        {
            "name": "footprints",
            "obstacle": [
                {
                    "shape": "cylinder",
                    "name": "lying",
                    "centre": [-100.0, 250.0],
                    "diameter": 60.0,
                    "height": 140.0,
                    "axis": "x",
                },
                {
                    "shape": "cylinder",
                    "name": "upright",
                    "centre": [100.0, 250.0],
                    "diameter": 60.0,
                    "height": 140.0,
                },
            ],
        },
        Path("footprints.toml"),
    )
    obs = SoakObserver(scenario)
    feed(
        obs,
        [
            sim_event(T0 + 1.0, "obstacle-added", "lying", (-100.0, 250.0)),
            sim_event(T0 + 1.0, "obstacle-added", "upright", (100.0, 250.0)),
        ],
    )
    line = "2026 INFO    services.vision.app: environment changed (appeared): {}"
    obs.line("vision", line.format("unknown@(-160,255), unknown@(160,255)"), T0 + 2.0)
    phantoms = obs.judge_phantoms(T0)
    assert [p["centre_mm"] for p in phantoms] == [[160.0, 255.0]]
