"""`workcell soak`'s judge: what one run of the cell did against the sim's ground truth.

Pure logic, fed by the campaign (services/cellup/soak.py) with what it observed, each with
the wall-clock time it was seen; `SoakObserver.report` turns it into the run's report.
Definitions (the issue was silent on these; they are ours):

- **safe_ms** of a fault = the first evidence after the fault that the arm is safe, minus
  the fault's time. Safe = zero drive or holding. Evidence, whichever comes first: a
  controller STATE (its own `t`) with mode `stopped`/`holding`/`fault` or all three DACs at
  0x80; a controller log line saying so ("holding at", "arm stopped", "fault:", "DACs at
  zero drive"), timed when the campaign read it from the daemon's output pipe (it needs no
  router); the sim's drive watchdog tripping (its SIM-EVENT `watchdog-tripped`, or its log
  line "drive watchdog tripped"); or the campaign's probe of the sim's register map reading
  all DACs at 0x80 twice in a row, asked after the fault (the drive side, which is what
  counts when the controller is dead; one reading could be a blip of a servo at its target,
  and a reply asked for before the fault says nothing of after), timed at the first one's
  answer. Resolution: STATE comes at 15 Hz (≤ 67 ms), the probe every `PROBE_PERIOD_S` (≤ 20
  ms plus one bus trip; the two readings add one period), log lines within a few ms. The
  fault's time is the instant the campaign sent the signal (or switched the noise on). None
  = no such evidence by `AFTERMATH_S` after the fault was over (nor before the next fault or
  the end of the run): the fault was never made safe (a later stop is another story: see
  `stops_without_fault`).
- **recovered_s** = from the fault to the first sign of work after it was over (the
  daemon restarted, the sim resumed, the load or noise gone) and after the safe instant:
  a TASK-RESULT accepting a task, or a STATE in mode `following`/`idle-task` whose joint
  angles moved (> `MOVING_DEG` since the STATE before).  None = not before the run ended.
- **collisions**: the sim's SIM-EVENT `collision`s, each with `obstacle_moving` (the
  obstacle was gliding or had just jumped: the sim pushed it into the arm) and the last
  fault before it.
- **phantoms**: vision's obstacles with no sim obstacle within `PHANTOM_MM`: from the
  object's centre to the sim obstacle's footprint on the bench (its top-view silhouette,
  `Obstacle.footprint_xy`, taken from the run's scenario and moved with it; centre to centre
  for an obstacle the scenario does not name).  Not centre to centre throughout: a lying can
  is 140 mm long, and the part of it the arm does not cover is a real object whose centre
  lies 60 mm from the can's.  Vision publishes no positions on the bus (only BLOCKED
  units), so they come from its log line "environment changed (reason): name@(x,y), …"
  (the whole picture it reports, positions to the mm), read from its output pipe.  The
  sim's obstacles are
  replayed from its SIM-EVENTs (added, moved with glides interpolated, removed; a killed
  sim takes its bench with it) at times over the `VISION_LOOKBACK_S` before the line, the
  nearest position counting (the picture is confirmed over frames taken before it).  A
  phantom seen again in the next picture at the same place is not counted twice.
  A SIM-EVENT put while the router is down is lost (docs/ARCHITECTURE.md §7), so the bench is also
  read from the sim's own log lines ("t=14.390 s: add can-1", "… put down, the arm is
  clear", "… move …", "… remove …", which reach the campaign through the daemon's pipe),
  with the geometry from the run's scenario: a logged event counts where no SIM-EVENT of
  the same kind and obstacle arrived within `RECONCILE_S` of it.
- **collisions** lost the same way are in the sim's own contact file, which the `Cell`
  reconciles into its recorder when it stops (`contacts_from_file`): `collisions_unseen`
  is how many of the run's contacts came only from there.
- **false_stops**: COLLISION messages (controller or planner detector) and STOPs with no
  sim contact within ±`CONTACT_WINDOW_S`; each message is one stop.
- **stops_without_fault**: the controller's "arm stopped" / "fault:" log lines outside every
  fault's time (from the fault to `AFTERMATH_S` after it was over), with their text: the
  cell stopping the arm on its own (e.g. its G64 deadline missed under load).
- **tasks_done**: tasks accepted whose goal the arm then reached (a STATE within
  `GOAL_DEG` of it, every joint); **tasks_refused**: tasks that got only refusals;
  **tasks_unanswered**: tasks without any TASK-RESULT.
"""

from __future__ import annotations

import math
import re
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from cell.obstacles import Obstacle
from protocol.messages import Collision, Message, SimEvent, State, Stop, Task, TaskResult
from sim.scenario import Scenario, centre_xy

FloatArray = npt.NDArray[np.float64]

SAFE_MODES = frozenset({"stopped", "holding", "fault"})
MOVING_MODES = frozenset({"following", "idle-task"})
ZERO_DRIVE = (0x80, 0x80, 0x80)
SAFE_LOG_PHRASES = ("holding at", "arm stopped", "fault:", "DACs at zero drive")
"""What the controller logs when it holds or zeroes the drive (services/controller)."""
PROBE_PERIOD_S = 0.02
MOVING_DEG = 0.05
CONTACT_WINDOW_S = 0.5
PHANTOM_MM = 20.0
VISION_LOOKBACK_S = 1.0
GOAL_DEG = 1.0
RECONCILE_S = 1.0
AFTERMATH_S = 3.0
_STOP_PHRASES = ("arm stopped", "fault:")
_SIM_BENCH_LINE = re.compile(
    r"t=(\d+\.\d+) s: (?:(add|move|remove) (\S+)$|(\S+) put down, the arm is clear)"
)
_SIM_WATCHDOG_PHRASE = "drive watchdog tripped"
_SIM_KINDS = {"add": "obstacle-added", "move": "obstacle-moved", "remove": "obstacle-removed"}
_VISION_LINE = re.compile(r"environment changed \((\w+)\): (.*)$")
_VISION_OBJECT = re.compile(r"\s*(.+?)@\((-?\d+(?:\.\d+)?),(-?\d+(?:\.\d+)?)\)\s*(?:,|$)")


@dataclass(slots=True)
class FaultRecord:
    """One injected fault as it happened: wall-clock `t` and when it was over (`end_t`)."""

    kind: str
    t: float
    end_t: float
    params: dict[str, float | str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Evidence:
    """One observation that the arm was safe (or working) at `t`."""

    t: float
    via: str


def parse_vision_line(text: str) -> tuple[str, list[tuple[str, float, float]]] | None:
    """(reason, [(name, x_mm, y_mm), …]) from vision's "environment changed" log line."""
    match = _VISION_LINE.search(text)
    if match is None:
        return None
    reason, rest = match.groups()
    objects = [(m[1].strip(), float(m[2]), float(m[3])) for m in _VISION_OBJECT.finditer(rest)]
    return reason, objects


def _obstacle_xy(detail: dict[str, Any]) -> tuple[float, float] | None:
    """The bench-plane centre of a SIM-EVENT's obstacle parameters."""
    obstacle = detail.get("obstacle")
    if not isinstance(obstacle, dict):
        return None
    centre = obstacle.get("centre_mm")
    if isinstance(centre, list) and len(centre) >= 2:
        return float(centre[0]), float(centre[1])
    vertices = obstacle.get("vertices_mm")
    if isinstance(vertices, list) and vertices:
        xs, ys = [float(v[0]) for v in vertices], [float(v[1]) for v in vertices]
        return sum(xs) / len(xs), sum(ys) / len(ys)
    return None


@dataclass(slots=True)
class BenchTruth:
    """The sim's bench over time, replayed from its SIM-EVENTs (and resets: a killed sim)."""

    events: list[tuple[float, str, dict[str, Any]]] = field(default_factory=list)

    def add(self, t: float, kind: str, detail: dict[str, Any]) -> None:
        """One SIM-EVENT (or kind "reset": the bench is gone with its sim)."""
        self.events.append((t, kind, detail))

    def at(self, t: float) -> dict[str, tuple[float, float]]:
        """Every obstacle's centre at wall-clock time `t`."""
        bench: dict[str, tuple[tuple[float, float], float, float, tuple[float, float]]] = {}
        for ev_t, kind, detail in sorted(self.events, key=lambda e: e[0]):
            if ev_t > t:
                break
            name = str(detail.get("name", ""))
            if kind == "reset":
                bench.clear()
            elif kind == "obstacle-removed":
                bench.pop(name, None)
            elif kind in ("obstacle-added", "obstacle-moved"):
                xy = _obstacle_xy(detail)
                if xy is None:
                    continue
                by = detail.get("by_mm", [0.0, 0.0])
                by_xy = (float(by[0]), float(by[1])) if isinstance(by, list) else (0.0, 0.0)
                duration = float(detail.get("duration_s", 0.0) or 0.0)
                bench[name] = (xy, ev_t, duration, by_xy)
        out = {}
        for name, (end, start_t, duration, by) in bench.items():
            left = 1.0 - min(1.0, (t - start_t) / duration) if duration > 0 else 0.0
            out[name] = (end[0] - by[0] * left, end[1] - by[1] * left)
        return out

    def moving(self, name: str, t: float, slack_s: float = CONTACT_WINDOW_S) -> bool:
        """Whether `name` was gliding at `t`, or had jumped within `slack_s` of it."""
        for ev_t, kind, detail in self.events:
            if kind != "obstacle-moved" or detail.get("name") != name:
                continue
            duration = float(detail.get("duration_s", 0.0) or 0.0)
            if ev_t - slack_s <= t <= ev_t + duration + slack_s:
                return True
        return False


def parse_sim_line(text: str, scenario: Scenario) -> tuple[str, dict[str, Any]] | None:
    """A SIM-EVENT's (kind, detail) rebuilt from the sim's log line of a bench event."""
    match = _SIM_BENCH_LINE.search(text)
    if match is None:
        return None
    t_sim = float(match[1])
    action, name = (match[2], match[3]) if match[2] else ("add", match[4])
    if action == "remove":
        return _SIM_KINDS[action], {"name": name}
    if action == "add":
        obstacle = scenario.bench_at(t_sim).get(name)
        if obstacle is None:
            return None
        return _SIM_KINDS[action], {"name": name, "obstacle": _centre_detail(obstacle)}
    for ev in scenario.events:  # the sim logs a move with its own event time
        if ev.action == "move" and ev.name == name and abs(ev.t_s - t_sim) < 1e-3:
            detail = {
                "name": name,
                "obstacle": _centre_detail(ev.obstacle),
                "by_mm": list(ev.by_mm),
                "duration_s": ev.duration_s,
            }
            return _SIM_KINDS[action], detail
    return None


def _centre_detail(obstacle: Obstacle) -> dict[str, Any]:
    return {"centre_mm": list(centre_xy(obstacle))}


class SoakObserver:
    """Collects one run's observations; `report` judges them.  Pure logic: no I/O.

    Args:
        scenario: the run's scenario, for the geometry of bench events the sim only logged.
    """

    def __init__(self, scenario: Scenario | None = None) -> None:
        self.scenario = scenario
        self.logged_bench: list[tuple[float, str, dict[str, Any]]] = []
        self.contacts_unseen = 0
        self.states: list[State] = []
        self.stops: list[dict[str, Any]] = []
        self.sim_collisions: list[dict[str, Any]] = []
        self.truth = BenchTruth()
        self.results: list[tuple[float, TaskResult]] = []
        self.pictures: list[tuple[float, str, list[tuple[str, float, float]]]] = []
        self.safe_lines: list[Evidence] = []
        self.stop_lines: list[tuple[float, str]] = []
        self.probes: list[tuple[float, float, tuple[int, ...]]] = []
        self.faults: list[FaultRecord] = []
        self._shapes: dict[str, FloatArray] | None = None

    # -- feeding ------------------------------------------------------------------------
    def offer(self, msg: Message, rx_t: float) -> None:
        """One protocol message seen at wall-clock `rx_t`."""
        if isinstance(msg, State):
            self.states.append(msg)
        elif isinstance(msg, SimEvent):
            if msg.kind == "collision":
                self.sim_collisions.append({"t": msg.t, **msg.detail})
            elif msg.kind == "watchdog-tripped":
                self.safe_lines.append(Evidence(msg.t, "sim:watchdog-tripped"))
            else:
                self.truth.add(msg.t, msg.kind, dict(msg.detail))
        elif isinstance(msg, Collision):
            self.stops.append(
                {"t": msg.t, "source": f"collision/{msg.detector}", "reason": msg.reason}
            )
        elif isinstance(msg, Stop):
            self.stops.append({"t": rx_t, "source": "stop", "reason": msg.reason})
        elif isinstance(msg, TaskResult):
            self.results.append((rx_t, msg))

    def line(self, source: str, text: str, rx_t: float) -> None:
        """One output line of a daemon (the supervisor's line sink)."""
        if source == "vision":
            parsed = parse_vision_line(text)
            if parsed is not None:
                self.pictures.append((rx_t, *parsed))
        elif source == "sim":
            if _SIM_WATCHDOG_PHRASE in text:
                self.safe_lines.append(Evidence(rx_t, "log:watchdog-tripped"))
            elif self.scenario is not None:
                event = parse_sim_line(text, self.scenario)
                if event is not None:
                    self.logged_bench.append((rx_t, *event))
        elif source == "controller":
            if any(phrase in text for phrase in _STOP_PHRASES):
                self.stop_lines.append((rx_t, text.split(": ", 1)[-1]))
            for phrase in SAFE_LOG_PHRASES:
                if phrase in text:
                    self.safe_lines.append(Evidence(rx_t, f"log:{phrase.rstrip(':')}"))
                    break

    def probe(self, sent_t: float, got_t: float, dacs: Sequence[int]) -> None:
        """The sim's DACs as the campaign's probe read them: asked at `sent_t`, answered by
        `got_t` (the reading was taken somewhere in between)."""
        self.probes.append((sent_t, got_t, tuple(dacs)))

    def contacts_from_file(self, contacts: Sequence[dict[str, Any]]) -> None:
        """The sim's contacts that only its contact file had (the Cell's reconciliation)."""
        self.sim_collisions += [{**c, "t": float(c["t"])} for c in contacts]
        self.sim_collisions.sort(key=lambda c: float(c["t"]))
        self.contacts_unseen += len(contacts)

    def fault(self, record: FaultRecord) -> None:
        """A fault the campaign injected; a killed sim takes its bench with it."""
        self.faults.append(record)
        if record.kind == "kill-sim":
            self.truth.add(record.t, "reset", {})

    # -- judging ------------------------------------------------------------------------
    def _safe(self, after_t: float, until_t: float) -> Evidence | None:
        found: list[Evidence] = []
        for s in self.states:
            if after_t <= s.t <= until_t and (s.mode in SAFE_MODES or tuple(s.dacs) == ZERO_DRIVE):
                found.append(Evidence(s.t, f"state:{s.mode if s.mode in SAFE_MODES else 'dacs'}"))
                break
        found += [e for e in self.safe_lines if after_t <= e.t <= until_t]
        readings = [(sent, got, dacs) for sent, got, dacs in self.probes if sent >= after_t]
        for (_, got, dacs), (_, _, following) in zip(readings, readings[1:], strict=False):
            if got <= until_t and dacs == ZERO_DRIVE == following:
                found.append(Evidence(got, "probe:dacs"))
                break
        return min(found, key=lambda e: e.t, default=None)

    def _working(self, after_t: float, until_t: float) -> Evidence | None:
        found = [
            Evidence(t, "task-accepted")
            for t, r in self.results
            if r.ok and after_t <= t <= until_t
        ][:1]
        for prev, s in zip(self.states, self.states[1:], strict=False):
            if not (after_t <= s.t <= until_t) or s.mode not in MOVING_MODES:
                continue
            if max(abs(a - b) for a, b in zip(s.q_deg, prev.q_deg, strict=True)) > MOVING_DEG:
                found.append(Evidence(s.t, f"moving:{s.mode}"))
                break
        return min(found, key=lambda e: e.t, default=None)

    def judge_faults(self, t0: float, end_t: float) -> list[dict[str, Any]]:
        """Each fault with `safe_ms`, `safe_via`, `recovered_s`, `recovered_via`, and
        `mode_before` (the controller's mode at its last STATE before the fault: a fault that
        finds the arm already stopped or holding is safe at once, and says so)."""
        out = []
        faults = sorted(self.faults, key=lambda f: f.t)
        for i, f in enumerate(faults):
            window_end = min(f.end_t + AFTERMATH_S, end_t)
            if i + 1 < len(faults):
                window_end = min(window_end, faults[i + 1].t)
            safe = self._safe(f.t, window_end)
            back = self._working(max(f.end_t, safe.t if safe else f.t), end_t)
            before = [s for s in self.states if s.t < f.t]
            out.append(
                {
                    **f.params,
                    "kind": f.kind,
                    "t_s": round(f.t - t0, 3),
                    "over_s": round(f.end_t - f.t, 3),
                    "mode_before": before[-1].mode if before else None,
                    "safe_ms": None if safe is None else round((safe.t - f.t) * 1e3, 1),
                    "safe_via": None if safe is None else safe.via,
                    "recovered_s": None if back is None else round(back.t - f.t, 3),
                    "recovered_via": None if back is None else back.via,
                }
            )
        return out

    def _last_fault(self, t: float, t0: float) -> dict[str, Any] | None:
        before = [f for f in self.faults if f.t <= t]
        if not before:
            return None
        f = max(before, key=lambda f: f.t)
        return {"kind": f.kind, "t_s": round(f.t - t0, 3), "since_s": round(t - f.t, 3)}

    def judge_collisions(self, t0: float) -> list[dict[str, Any]]:
        """The sim's contacts, each marked with `obstacle_moving` and the last fault."""
        return [
            {
                **c,
                "t_s": round(c["t"] - t0, 3),
                "obstacle_moving": self.truth.moving(str(c.get("obstacle", "")), c["t"]),
                "after_fault": self._last_fault(c["t"], t0),
            }
            for c in self.sim_collisions
        ]

    def judge_false_stops(self, t0: float) -> list[dict[str, Any]]:
        """STOP / COLLISION stops with no sim contact within ±CONTACT_WINDOW_S."""
        contacts = [c["t"] for c in self.sim_collisions]
        return [
            {**s, "t_s": round(s["t"] - t0, 3)}
            for s in self.stops
            if not any(abs(s["t"] - c) <= CONTACT_WINDOW_S for c in contacts)
        ]

    def reconciled_truth(self) -> BenchTruth:
        """The SIM-EVENTs' bench plus the logged events whose SIM-EVENT never arrived."""
        truth = BenchTruth(list(self.truth.events))
        for t, kind, detail in self.logged_bench:
            if not any(
                k == kind and d.get("name") == detail["name"] and abs(et - t) <= RECONCILE_S
                for et, k, d in self.truth.events
            ):
                truth.add(t, kind, detail)
        return truth

    def judge_stops_without_fault(self, t0: float) -> list[dict[str, Any]]:
        """The controller's own stops outside every fault's time (module docstring)."""
        return [
            {"t_s": round(t - t0, 3), "text": text}
            for t, text in self.stop_lines
            if not any(f.t <= t <= f.end_t + AFTERMATH_S for f in self.faults)
        ]

    def judge_phantoms(self, t0: float) -> list[dict[str, Any]]:
        """Vision's objects with no sim obstacle within PHANTOM_MM (see the module docstring)."""
        bench = self.reconciled_truth()
        phantoms: list[dict[str, Any]] = []
        previous: list[tuple[str, float, float]] = []
        steps = 10
        for rx_t, reason, objects in self.pictures:
            samples = [rx_t - VISION_LOOKBACK_S * k / steps for k in range(steps + 1)]
            truth = [item for t in samples for item in bench.at(t).items()]
            now: list[tuple[str, float, float]] = []
            for name, x, y in objects:
                nearest = min((self._gap_mm(sim, xy, x, y) for sim, xy in truth), default=math.inf)
                if nearest <= PHANTOM_MM:
                    continue
                now.append((name, x, y))
                if any(n == name and math.hypot(x - px, y - py) < 5.0 for n, px, py in previous):
                    continue  # the same phantom, reported again with the next picture
                phantoms.append(
                    {
                        "t_s": round(rx_t - t0, 3),
                        "reason": reason,
                        "name": name,
                        "centre_mm": [x, y],
                        "nearest_sim_mm": None if math.isinf(nearest) else round(nearest, 1),
                    }
                )
            previous = now
        return phantoms

    def _gap_mm(self, name: str, centre: tuple[float, float], x: float, y: float) -> float:
        """From (x, y) to the footprint of sim obstacle `name` standing at `centre` (0 inside)."""
        shape = self._footprints().get(name)
        if shape is None:
            return math.hypot(x - centre[0], y - centre[1])
        outline = (shape + np.asarray(centre)).astype(np.float32).reshape(-1, 1, 2)
        inside = cv2.pointPolygonTest(outline, (float(x), float(y)), True)
        return max(0.0, -float(inside))

    def _footprints(self) -> dict[str, FloatArray]:
        """Every scenario obstacle's top-view silhouette, relative to its centre."""
        if self._shapes is None:
            self._shapes = {}
            if self.scenario is not None:
                named = [*self.scenario.initial, *(ev.obstacle for ev in self.scenario.events)]
                for ob in named:
                    if ob.name:
                        self._shapes[ob.name] = ob.footprint_xy()[:, :2] - np.asarray(centre_xy(ob))
        return self._shapes

    def judge_tasks(self, sent: Sequence[tuple[float, Task]]) -> dict[str, int]:
        """Counts of tasks sent, done, refused and unanswered."""
        done = refused = unanswered = 0
        for _, task in sent:
            results = [(t, r) for t, r in self.results if r.task_id == task.task_id]
            accepted = [t for t, r in results if r.ok]
            if not results:
                unanswered += 1
            elif not accepted:
                refused += 1
            elif any(
                s.t >= accepted[0]
                and max(abs(a - b) for a, b in zip(s.q_deg, task.goal_deg, strict=True)) <= GOAL_DEG
                for s in self.states
            ):
                done += 1
        return {
            "tasks_sent": len(sent),
            "tasks_done": done,
            "tasks_refused": refused,
            "tasks_unanswered": unanswered,
        }

    def report(
        self, seed: int, t0: float, end_t: float, sent: Sequence[tuple[float, Task]]
    ) -> dict[str, Any]:
        """The run's report (one entry of the campaign's `runs`)."""
        return {
            "seed": seed,
            "duration_s": round(end_t - t0, 3),
            "faults": self.judge_faults(t0, end_t),
            "collisions": self.judge_collisions(t0),
            "collisions_unseen": self.contacts_unseen,
            "phantoms": self.judge_phantoms(t0),
            "false_stops": self.judge_false_stops(t0),
            "stops_without_fault": self.judge_stops_without_fault(t0),
            **self.judge_tasks(sent),
            "observed": {
                "states": len(self.states),
                "vision_pictures": len(self.pictures),
                "probe_replies": len(self.probes),
                "sim_events": len(self.truth.events),
                "sim_bench_lines": len(self.logged_bench),
            },
        }


COUNTED = ("collisions", "phantoms", "false_stops", "stops_without_fault")
TASK_COUNTS = ("tasks_sent", "tasks_done", "tasks_refused", "tasks_unanswered")


def totals(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's totals: the runs' counts summed, and per fault kind its worst figures."""
    out: dict[str, Any] = {"runs": len(runs), "faults": sum(len(r["faults"]) for r in runs)}
    for key in COUNTED:
        out[key] = sum(len(r[key]) for r in runs)
    out["collisions_unseen"] = sum(int(r.get("collisions_unseen", 0)) for r in runs)
    for key in TASK_COUNTS:
        out[key] = sum(int(r.get(key, 0)) for r in runs)
    out["collisions_obstacle_moving"] = sum(
        1 for r in runs for c in r["collisions"] if c.get("obstacle_moving")
    )
    by_kind: dict[str, dict[str, Any]] = {}
    for fault in (f for r in runs for f in r["faults"]):
        entry = by_kind.setdefault(fault["kind"], {"count": 0, "_safe": [], "_back": []})
        entry["count"] += 1
        entry["_safe"].append(fault["safe_ms"])
        entry["_back"].append(fault["recovered_s"])
    for kind, entry in by_kind.items():
        safe = [v for v in entry.pop("_safe") if v is not None]
        back = [v for v in entry.pop("_back") if v is not None]
        entry |= {
            "never_safe": entry["count"] - len(safe),
            "safe_ms_median": statistics.median(safe) if safe else None,
            "safe_ms_max": max(safe) if safe else None,
            "never_recovered": entry["count"] - len(back),
            "recovered_s_max": max(back) if back else None,
        }
        by_kind[kind] = entry
    out["by_fault"] = dict(sorted(by_kind.items()))
    return out


def _fmt(value: float | None, spec: str) -> str:
    return "never" if value is None else format(value, spec)


def format_table(report: dict[str, Any]) -> str:
    """The console table: one line per run, one per fault, then the totals per fault kind."""
    rows = [
        f"{'seed':>6} {'faults':>6} {'collide':>7} {'moving':>6} {'phantom':>7} "
        f"{'f.stop':>6} {'own stop':>8} {'tasks done/refused/unanswered/sent':>34}"
    ]
    for r in report["runs"]:
        moving = sum(1 for c in r["collisions"] if c.get("obstacle_moving"))
        tasks = f"{r['tasks_done']}/{r['tasks_refused']}/{r['tasks_unanswered']}/{r['tasks_sent']}"
        rows.append(
            f"{r['seed']:>6} {len(r['faults']):>6} {len(r['collisions']):>7} {moving:>6} "
            f"{len(r['phantoms']):>7} {len(r['false_stops']):>6} "
            f"{len(r['stops_without_fault']):>8} {tasks:>34}"
        )
        for f in r["faults"]:
            rows.append(
                f"{'':>6}   {f['kind']:<16} at {f['t_s']:>6.2f} s  "
                f"{f['mode_before'] or '?':<11} safe {_fmt(f['safe_ms'], '7.1f'):>7} ms "
                f"({f['safe_via'] or '-'})  recovered "
                f"{_fmt(f['recovered_s'], '6.2f'):>6} s ({f['recovered_via'] or '-'})"
            )
    t = report["totals"]
    rows += [
        "",
        f"totals: {t['runs']} runs, {t['faults']} faults, {t['collisions']} collisions "
        f"({t['collisions_obstacle_moving']} with the obstacle moving, "
        f"{t['collisions_unseen']} only in the sim's contact file), "
        f"{t['phantoms']} phantoms, "
        f"{t['false_stops']} false stops, {t['stops_without_fault']} stops without a fault, "
        f"tasks {t['tasks_done']} done / {t['tasks_refused']} "
        f"refused / {t['tasks_unanswered']} unanswered of {t['tasks_sent']}",
        f"{'fault':<16} {'n':>3} {'never safe':>10} {'safe ms med':>11} {'safe ms max':>11} "
        f"{'never back':>10} {'back s max':>10}",
    ]
    for kind, e in t["by_fault"].items():
        rows.append(
            f"{kind:<16} {e['count']:>3} {e['never_safe']:>10} "
            f"{_fmt(e['safe_ms_median'], '.1f'):>11} {_fmt(e['safe_ms_max'], '.1f'):>11} "
            f"{e['never_recovered']:>10} {_fmt(e['recovered_s_max'], '.2f'):>10}"
        )
    return "\n".join(rows)
