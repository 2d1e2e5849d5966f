"""The Overseer (§3.3, fig 3.11): hands paths to the controller and watches them being followed.

**One task owns planning** (`run_planning`).  Everything that can change the task in hand —
a TASK, a re-plan (a new world model, the controller back, a collision recovered from), a
via point passed, a collision, a transient marker, a recovery that timed out — is an event
on one bounded queue, handled in order by that task alone: it assigns `active`, plans (in a
worker thread, so the loop keeps serving the bus) and sends loci.  A plan is sent only if
the world model it was planned in is still the current one; otherwise it is planned again.
The listeners only turn messages into events, and keep what they alone own: vision's world
model and the arm's last configuration.

The listeners:

* vision: SOF / BLOCKED… / EOF transfers build a new `WorldModel` (swapped atomically —
  one reference assignment on the loop); every changed world model, and the one that
  follows ENVIRONMENT-CHANGED, asks for a re-plan of the active task from the arm's
  current configuration (waiting at most `world_wait_s` for that transfer);
* vision's liveliness (world continuity, docs/ARCHITECTURE.md §6a): until the first transfer
  from vision, and again from the moment vision's token goes (its puts may be lost from then
  on), the planner has no world model from vision: it refuses tasks with that reason and
  sends WORLD-REQUEST to vision once a `world_request_s` while vision is there;
* the controller's liveliness: while it is gone the arm's configuration is unknown (tasks
  are refused); at its first STATE back (not calibrating) the active task is re-planned
  from there, since the controller held or stopped meanwhile and waits for a new locus;
* operator: TASK → feasibility → plan → TASK-RESULT to the sender and a locus to the
  controller (SOF / TRAJECTORY… / EOF); after a task's last repetition, the way home
  (`home_deg`, where the controller's idle task starts) is planned and sent the same way,
  as task 0;
* controller: STATE (the arm's configuration and mode), NEW-DEMAND (markers for the Peak
  Detector), VIA-POINT (the end of a repetition: §7.3 adaption and the next repetition),
  COLLISION;
* motor currents: the Peak Detector; a collision sends STOP (§7.4 a).

**After a collision** (§9.6) — the controller's COLLISION or the planner's own STOP — the
task stays active: its §7.3 learning is forgotten (the look-up table selection restored),
and once the controller has backed off along the path and holds (its next STATE in mode
holding), the rest of the task is re-planned in the current world and resumed.  If the
controller does not hold within `recovery_timeout_s` (it stays stopped when it cannot back
off, or when the task collided too often), the task fails with the collision's reason.

Bad input is logged, counted in `stats` and changes nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from protocol.bus import Bus
from protocol.codes import Code
from protocol.errors import DecodeError, WorkcellError
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    ArmMode,
    Collision,
    EnvironmentChanged,
    LutChange,
    MotorCurrents,
    MoveFlags,
    NewDemand,
    Q,
    State,
    Stop,
    Task,
    TaskResult,
    ViaPoint,
    WorldRequest,
    as_q,
)
from protocol.transfer import TransferReceiver, decode_blocked, encode_locus
from services.planner.adapter import CurrentAdapter, joints_moving
from services.planner.config import PlannerConfig
from services.planner.peaks import PeakDetector
from services.planner.search import NoPath
from services.planner.tasks import TaskPlan, TaskPlanner
from services.planner.world import Infeasible, WorldModel

log = logging.getLogger(__name__)

HOME_TASK_ID = 0
"""The task id of the planner's own way home after a task (operators' tasks count from 1)."""

VISION = "vision"
CONTROLLER = "controller"
NO_WORLD_YET = "no world model from vision yet"
VISION_LOST = "vision was lost and has not re-sent its world model since"
EVENT_QUEUE = 256
"""Events waiting for the planning task; a TASK that finds it full is refused (busy)."""
WORLD_RETRIES = 3
"""A plan overtaken by a new world model is planned again at most this often."""


@dataclass(kw_only=True)
class ActiveTask:
    """The task being executed: what was asked, the plan in force, and what is learned.

    Owned by the planning task: nothing else changes it.
    """

    task: Task
    sender: str | None  # who to answer (None: the planner's own way home)
    plan: TaskPlan
    adapter: CurrentAdapter
    start_deg: Q
    path_id: int = 0
    locus_moves: int = 0
    task_moves: tuple[int, ...] = ()  # locus move number that ends at each task point
    repetitions_done: int = 0
    passed: int = 0  # task points (via points, GOAL) the arm has passed
    passed_base: int = 0  # ... before the current locus began
    world_version: int = 0  # the world model the plan in force was made in
    collision: str | None = None
    """Set after a collision until the controller holds (then re-planned) or time runs out."""


@dataclass(frozen=True, slots=True)
class TaskRequested:
    task: Task
    sender: str


@dataclass(frozen=True, slots=True)
class ReplanWanted:
    reason: str


@dataclass(frozen=True, slots=True)
class ViaPointPassed:
    msg: ViaPoint


@dataclass(frozen=True, slots=True)
class CollisionSeen:
    reason: str


@dataclass(frozen=True, slots=True)
class ModeSeen:
    """The controller's STATE changed mode (from `before`, None: unknown)."""

    mode: str
    before: str | None


@dataclass(frozen=True, slots=True, kw_only=True)
class MarkerSeen:
    """A transient marker of the Peak Detector after NEW-DEMAND for `move` of `path_id`."""

    path_id: int
    move: int
    joint: int
    sign: int


@dataclass(frozen=True, slots=True)
class RecoveryTimedOut:
    active: ActiveTask


Event = (
    TaskRequested
    | ReplanWanted
    | ViaPointPassed
    | CollisionSeen
    | ModeSeen
    | MarkerSeen
    | RecoveryTimedOut
)


@dataclass
class OverseerStats:
    """Counters the daemon logs and tests read."""

    worlds: int = 0
    plans: int = 0
    loci: int = 0
    refused: int = 0
    stops: int = 0
    lut_changes: int = 0
    collisions: int = 0
    recoveries: int = 0
    stale_plans: int = 0
    rejected: Counter[str] = field(default_factory=Counter)


class Overseer:
    """The planner daemon's brain; `run_*` coroutines are the TaskGroup's tasks."""

    def __init__(self, cfg: PlannerConfig, bus: Bus, world: WorldModel) -> None:
        self.cfg = cfg
        self.bus = bus
        self.world = world
        self.stats = OverseerStats()
        self.current_deg: Q | None = None
        self.active: ActiveTask | None = None
        """The task in hand; assigned by the planning task only."""
        self.detector = PeakDetector(cfg.peaks)
        self._events: asyncio.Queue[Event] = asyncio.Queue(EVENT_QUEUE)
        self._receiver = TransferReceiver(CONTENT_BLOCKED)
        self._replan_queued = False
        self._replan_forced = False
        self._path_ids = 0
        self._demand: tuple[int, int] = (0, -1)  # (path_id, move) of the last NEW-DEMAND
        self._mode: str | None = None
        self.world_changed = asyncio.Condition()
        """Notified when a world model arrives or vision's liveliness changes."""
        self._env_pending: asyncio.TimerHandle | None = None
        """ENVIRONMENT-CHANGED came; vision's new world model is on its way (until then)."""
        self.world_missing: str | None = NO_WORLD_YET
        """Why there is no world model from vision to plan in (None: there is one)."""
        self._vision_alive = False
        self._arm_resync = False
        """The controller was lost: re-plan the active task at its first STATE back."""
        self._recovery_timer: asyncio.TimerHandle | None = None

    def _reject(self, reason: str, detail: object) -> None:
        self.stats.rejected[reason] += 1
        log.warning("rejected input (%s): %s", reason, detail)

    def _post(self, event: Event) -> bool:
        """Queue an event for the planning task; False (counted) when the queue is full."""
        try:
            self._events.put_nowait(event)
        except asyncio.QueueFull:
            self._reject("planner busy", type(event).__name__)
            return False
        return True

    def _want_replan(self, reason: str, *, forced: bool = True) -> None:
        """Ask for one re-plan of the active task; bursts coalesce into one.  Not `forced`
        (a new world model): only if the plan in force was made in an older one."""
        self._replan_forced |= forced
        if not self._replan_queued:
            self._replan_queued = self._post(ReplanWanted(reason))

    # ----------------------------------------------------------------- vision

    async def run_vision(self) -> None:
        """Transfers of BLOCKED units and ENVIRONMENT-CHANGED from vision."""
        codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE, Code.ENVIRONMENT_CHANGED)
        async with self.bus.subscribe(*codes, sender="vision", maxsize=4096) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    if isinstance(env.message, EnvironmentChanged):
                        log.info("environment changed (%s): re-planning", env.message.reason)
                        self._expect_world()
                        continue
                    body = self._receiver.offer(env.message, env.key.sender)
                    if body is not None:
                        await self._apply_transfer(body)

    def _expect_world(self) -> None:
        """After ENVIRONMENT-CHANGED, re-plan in the world vision is sending, not the stale
        one (a stale locus could cross the new obstacle); after `world_wait_s` without it,
        re-plan in the last one."""
        if self._env_pending is not None:
            self._env_pending.cancel()
        self._env_pending = asyncio.get_running_loop().call_later(
            self.cfg.world_wait_s, self._world_overdue
        )

    def _world_overdue(self) -> None:
        self._env_pending = None
        log.warning(
            "no world model within %.1f s of ENVIRONMENT-CHANGED: re-planning in the last one",
            self.cfg.world_wait_s,
        )
        self._want_replan("environment changed, no new world model")

    async def _apply_transfer(self, body: bytes) -> None:
        grid = self.world.grid
        if body == b"":
            units = grid.empty()  # SOF then EOF: no obstacles, all clear (§3.4)
        else:
            try:
                step_deg, units = decode_blocked(body)
            except DecodeError as err:
                self._reject("bad blocked body", err)
                return
            if abs(step_deg - grid.step_deg) > 1e-9 or units.shape != grid.shape:
                self._reject(
                    "grid mismatch",
                    f"transfer at {step_deg}° {units.shape}, "
                    f"planner grid {grid.step_deg}° {grid.shape}",
                )
                return
        # A re-sent world (vision answering WORLD-REQUEST or the planner's return) that
        # matches the one planned in changes nothing: no re-plan, no superseded locus.
        changed = self.world_missing is not None or not np.array_equal(
            units, self.world.dynamic_blocked
        )
        self.world = self.world.with_vision(units, self.world.version + 1)
        self.stats.worlds += 1
        log.info(
            "world model %d: %d dynamic BLOCKED units%s",
            self.world.version,
            int(units.sum()),
            "" if changed else " (unchanged)",
        )
        expected = self._env_pending is not None
        if expected:
            self._env_pending.cancel()  # type: ignore[union-attr]
            self._env_pending = None
        async with self.world_changed:
            self.world_missing = None
            self.world_changed.notify_all()
        if changed or expected:  # the controller keeps out of the area until a new locus
            self._want_replan(f"world model {self.world.version}", forced=False)

    async def run_vision_alive(self) -> None:
        """Vision's liveliness: once it goes, its world model can no longer be trusted."""
        async with self.bus.watch_alive(VISION) as changes:
            async for up in changes:
                async with self.world_changed:
                    self._vision_alive = up
                    if not up and self.world_missing is None:
                        self.world_missing = VISION_LOST
                        log.warning("vision lost: tasks are refused until it re-sends its world")
                    self.world_changed.notify_all()

    async def run_world_requests(self) -> None:
        """While there is no world model from vision and vision is there, ask for one
        (WORLD-REQUEST) every `world_request_s`: a request or its answer sent while the
        router's routes are still being rebuilt can be lost."""
        while True:
            async with self.world_changed:
                await self.world_changed.wait_for(
                    lambda: self._vision_alive and self.world_missing is not None
                )
            log.info("asking vision for its world model")
            await self._send(VISION, WorldRequest(reason=self.world_missing or ""))
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.cfg.world_request_s), self.world_changed:
                    await self.world_changed.wait_for(
                        lambda: self.world_missing is None or not self._vision_alive
                    )

    # ----------------------------------------------------------------- listeners

    async def run_tasks(self) -> None:
        """TASK messages from anyone (the operator's `workcell task`)."""
        async with self.bus.subscribe(Code.TASK, maxsize=64) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    task = env.message
                    assert isinstance(task, Task)
                    sender = env.key.sender
                    if not self._post(TaskRequested(task, sender)):
                        await self._send(sender, TaskResult(task.task_id, False, "planner busy"))

    async def run_controller(self) -> None:
        """STATE, NEW-DEMAND, VIA-POINT and COLLISION from the controller."""
        codes = (Code.STATE, Code.NEW_DEMAND, Code.VIA_POINT, Code.COLLISION)
        async with self.bus.subscribe(*codes, sender="controller", maxsize=1024) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    msg = env.message
                    if isinstance(msg, State):
                        self._on_state(msg)
                    elif isinstance(msg, NewDemand):
                        self.detector.new_demand(msg.move, msg.t)
                        self._demand = (msg.path_id, msg.move)
                    elif isinstance(msg, ViaPoint):
                        self.current_deg = msg.q_deg
                        self._post(ViaPointPassed(msg))
                    elif isinstance(msg, Collision):
                        log.warning(
                            "collision reported by %s on joint %d: %s",
                            msg.detector,
                            msg.joint,
                            msg.reason,
                        )
                        self._post(CollisionSeen(f"{msg.detector}: {msg.reason}"))

    def _on_state(self, msg: State) -> None:
        self.current_deg = msg.q_deg
        if msg.mode != self._mode:
            self._post(ModeSeen(msg.mode, self._mode))
            self._mode = msg.mode
        if self._arm_resync and msg.mode != ArmMode.CALIBRATING:
            self._arm_resync = False
            log.info("controller back at %s: re-planning from there", msg.q_deg)
            self._want_replan("controller back")

    async def run_controller_alive(self) -> None:
        """The controller's liveliness: when it goes (a crash, a router outage) the arm's
        configuration is unknown until its next STATE, and the locus in progress is lost to
        it (it holds or stops and waits for a new one), so the active task is re-planned
        from that STATE."""
        async with self.bus.watch_alive(CONTROLLER) as changes:
            async for up in changes:
                if not up:
                    log.warning("controller lost: the arm's configuration is unknown")
                    self.current_deg = None
                    self._mode = None
                    self._arm_resync = True

    async def run_currents(self) -> None:
        """Motor currents → Peak Detector → transient markers and collision STOPs."""
        async with self.bus.subscribe(Code.MOTOR_CURRENTS, maxsize=256) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    msg = env.message
                    assert isinstance(msg, MotorCurrents)
                    try:
                        events = self.detector.feed(msg.t0, msg.rate_hz, msg.samples, msg.dacs)
                    except ValueError as err:
                        self._reject("bad motor currents", err)
                        continue
                    for e in events:
                        path_id, move = self._demand
                        if e.kind == "transient" and move >= 0:
                            self._post(
                                MarkerSeen(path_id=path_id, move=move, joint=e.joint, sign=e.marker)
                            )
                        elif e.kind == "collision" and (
                            e.reason == "level" or self.cfg.stop_on_unexpected_transient
                        ):
                            self.stats.stops += 1
                            reason = f"peak detector: joint {e.joint} {e.reason} at t={e.t:.3f}"
                            await self._send("controller", Stop(reason))
                            self._post(CollisionSeen(reason))

    # ----------------------------------------------------------------- planning

    async def run_planning(self) -> None:
        """The one task that plans: every event in order (see the module doc)."""
        while True:
            event = await self._events.get()
            match event:
                case TaskRequested(task, sender):
                    await self._begin(task, sender)
                case ReplanWanted(reason):
                    forced = self._replan_forced
                    self._replan_queued = self._replan_forced = False
                    await self._replan(reason, forced)
                case ViaPointPassed(msg):
                    await self._on_via_point(msg)
                case CollisionSeen(reason):
                    self._on_collision(reason)
                case ModeSeen(mode, before):
                    self._on_mode(mode, before)
                case MarkerSeen():
                    self._on_marker(event)
                case RecoveryTimedOut(active):
                    await self._recovery_timed_out(active)

    async def _plan_current(self, task: Task, start: Q | None) -> tuple[TaskPlan, WorldModel]:
        """Plan `task` from `start` in the current world model; planned again (up to
        `WORLD_RETRIES` times) when a new world model arrived meanwhile.

        Raises:
            Infeasible, NoPath: no plan.
        """
        attempt = 0
        while True:
            world = self.world
            plan = await asyncio.to_thread(TaskPlanner(self.cfg, world).plan, task, start)
            if self.world is world or attempt == WORLD_RETRIES:
                return plan, world
            attempt += 1
            self.stats.stale_plans += 1
            log.info("task %d: world %d came while planning", task.task_id, self.world.version)

    async def _begin(self, task: Task, sender: str | None) -> None:
        """Plan a task from where the arm is and send its first locus; answer `sender`
        (None for the planner's own way home: nobody to answer)."""
        try:
            if self.world_missing is not None:
                raise Infeasible(f"{self.world_missing}: not planning blind (asked vision for it)")
            plan, world = await self._plan_current(task, self.current_deg)
        except (Infeasible, NoPath) as err:
            self.stats.refused += 1
            log.info("task %d refused: %s", task.task_id, err)
            await self._send(sender, TaskResult(task.task_id, False, str(err)))
            return
        self._end_recovery()
        # A repetition starts where this plan started: the arm's configuration as planned,
        # i.e. clipped into the joint limits (a servo overshoot past a limit reads 180.01°).
        start = as_q(plan.path_deg[0]) if task.start_deg is None else task.start_deg
        vital = tuple(task.vital) if task.vital else (True,) * (len(task.via_deg) + 1)
        moving = joints_moving(plan.path_deg, plan.task_points[plan.lead :])
        self.active = ActiveTask(
            task=task,
            sender=sender,
            plan=plan,
            adapter=CurrentAdapter(vital, self.cfg.adaption, moving),
            start_deg=start,
        )
        await self._send_plan(self.active, plan, world)
        await self._send(
            sender,
            TaskResult(
                task.task_id,
                True,
                "",
                tuple(as_q(p) for p in plan.path_deg),
                plan.motion_time_s,
                plan.plan_ms,
            ),
        )

    async def _send_plan(
        self, active: ActiveTask, plan: TaskPlan, world: WorldModel, passed: int = 0
    ) -> None:
        """Send a plan of `active` as the controller's next locus, with the flag bytes the
        adapter learned.

        Args:
            world: the world model it was planned in.
            passed: task points already behind the arm (a re-plan covers only the rest).
        """
        self._path_ids += 1
        locus, ends = plan.locus(self._path_ids, self.cfg.intermediate_step_deg)
        ends = ends[plan.lead :]
        learned = {move: active.adapter.flags(passed + k) for k, move in enumerate(ends)}
        locus = replace(
            locus,
            moves=tuple(
                replace(m, flags=learned[i])
                if learned.get(i, MoveFlags.VITAL) != MoveFlags.VITAL
                and not m.flags & MoveFlags.VITAL
                else m
                for i, m in enumerate(locus.moves)
            ),
        )
        active.plan, active.path_id, active.locus_moves = plan, locus.path_id, len(locus.moves)
        active.task_moves, active.passed, active.passed_base = ends, passed, passed
        active.world_version = world.version
        await self.bus.send_transfer("controller", CONTENT_TRAJECTORY, encode_locus(locus))
        self.stats.plans += 1
        self.stats.loci += 1
        log.info(
            "locus %d: %d moves, %.2f s of motion, planned in %.1f ms",
            locus.path_id,
            len(locus.moves),
            plan.motion_time_s,
            plan.plan_ms,
        )

    async def _replan(self, reason: str, forced: bool) -> None:
        """Re-plan the rest of the active task from the arm's current configuration (not
        `forced`: only if its plan was made in an older world model)."""
        active = self.active
        if active is None or self.current_deg is None:
            return
        if not forced and active.world_version == self.world.version:
            return  # planned in this world already (it came while the task was planned)
        if self._env_pending is not None:
            log.info("re-plan of task %d waits for vision's new world", active.task.task_id)
            return  # the transfer asks again
        if self.world_missing is not None:
            # The world model from vision arrives as a transfer, which re-plans.
            log.info("re-plan of task %d waits for vision's world", active.task.task_id)
            return
        if active.collision is not None:
            log.info("re-plan of task %d waits for the controller to back off", active.task.task_id)
            return
        remaining = _remaining(active)
        if remaining is None:
            return  # the GOAL is reached; nothing left to re-plan
        passed = active.passed
        try:
            plan, world = await self._plan_current(remaining, self.current_deg)
        except (Infeasible, NoPath) as err:
            # No locus: the controller keeps holding (ENVIRONMENT-CHANGED hold). The task
            # stays active, so the next world model (the obstacle moving on) re-plans it.
            self.stats.refused += 1
            log.warning("re-plan of task %d failed, holding: %s", active.task.task_id, err)
            await self._send(
                active.sender,
                TaskResult(active.task.task_id, False, f"re-plan failed, holding: {err}"),
            )
            return
        log.info("task %d re-planned (%s)", active.task.task_id, reason)
        await self._send_plan(active, plan, world, passed)

    async def _on_via_point(self, msg: ViaPoint) -> None:
        active = self.active
        if active is None or msg.path_id != active.path_id:
            return
        active.passed = max(
            active.passed, sum(1 for m in active.task_moves if m <= msg.move) + active.passed_base
        )
        if msg.move != active.locus_moves - 1:
            return
        active.repetitions_done += 1
        changes = active.adapter.end_repetition()
        if active.repetitions_done >= active.task.repeat:
            log.info(
                "task %d done after %d repetition(s)", active.task.task_id, active.repetitions_done
            )
            self.active = None
            if active.task.task_id != HOME_TASK_ID:
                await self._go_home()
            return
        again = replace(active.task, start_deg=active.start_deg)
        try:
            plan, world = await self._plan_current(again, self.current_deg)
        except (Infeasible, NoPath) as err:
            self.active = None
            await self._send(
                active.sender, TaskResult(active.task.task_id, False, f"repetition failed: {err}")
            )
            return
        await self._send_plan(active, plan, world)
        for change in changes:  # move numbers of the new locus
            if change.move < len(active.task_moves):
                await self._send("controller", replace(change, move=active.task_moves[change.move]))
                self.stats.lut_changes += 1

    async def _go_home(self) -> None:
        """After a task: the way back to `home_deg`, planned in the world as it is now."""
        home, here = self.cfg.home_deg, self.current_deg
        if not self.cfg.go_home or here is None:
            return
        if np.abs(np.subtract(here, home)).max() < 1.0:
            return  # already there
        log.info("planning the way home to %s", home)
        await self._begin(Task(task_id=HOME_TASK_ID, goal_deg=home, vital=(True,)), None)

    def _on_marker(self, m: MarkerSeen) -> None:
        active = self.active
        if active is not None and m.path_id == active.path_id:
            active.adapter.marker(_task_move(active, m.move), m.joint, m.sign)

    # ----------------------------------------------------------------- collisions (§9.6)

    def _on_collision(self, reason: str) -> None:
        """A collision: the task waits for the controller to back off (see the module doc)."""
        self.stats.collisions += 1
        active = self.active
        if active is None or active.collision is not None:
            return  # nothing in hand, or already recovering (both detectors saw it)
        active.collision = reason
        active.adapter = active.adapter.restored()
        self._recovery_timer = asyncio.get_running_loop().call_later(
            self.cfg.recovery_timeout_s, self._post, RecoveryTimedOut(active)
        )
        log.warning(
            "task %d: collision (%s); re-planning once the controller has backed off",
            active.task.task_id,
            reason,
        )

    def _on_mode(self, mode: str, before: str | None) -> None:
        """The controller holding and waiting for a locus: after a collision (it backed off,
        or held on a following error), or after a stop for its link (it holds again once the
        link is healthy): the active task is re-planned from there."""
        active = self.active
        if mode != ArmMode.HOLDING or active is None:
            return
        if active.collision is not None:
            self._end_recovery()
            active.collision = None
            self.stats.recoveries += 1
            self._want_replan("the controller backed off after the collision")
        elif before == ArmMode.STOPPED:
            self._want_replan("the controller holds again after a stop")

    async def _recovery_timed_out(self, active: ActiveTask) -> None:
        if self.active is not active or active.collision is None:
            return
        self.active = None
        log.warning("task %d failed: the controller did not recover", active.task.task_id)
        await self._send(
            active.sender,
            TaskResult(
                active.task.task_id, False, f"collision: {active.collision}; the arm is stopped"
            ),
        )

    def _end_recovery(self) -> None:
        if self._recovery_timer is not None:
            self._recovery_timer.cancel()
            self._recovery_timer = None

    async def _send(
        self, recipient: str | None, msg: TaskResult | Stop | LutChange | WorldRequest
    ) -> None:
        if recipient is None:  # the planner's own way home: nobody asked
            return
        try:
            async with asyncio.timeout(self.cfg.reply_timeout_s):
                await self.bus.send(recipient, msg)
        except (TimeoutError, WorkcellError) as err:
            log.error("could not send %s to %s: %s", msg.code.value, recipient, err)


def _task_move(active: ActiveTask, locus_move: int) -> int:
    """The task move (0 = to the first task point) a locus move belongs to."""
    for k, end in enumerate(active.task_moves):
        if locus_move <= end:
            return k
    return len(active.task_moves)


def _remaining(active: ActiveTask) -> Task | None:
    """The active task from where the arm is now: its via points not yet passed, then GOAL."""
    task = active.task
    n_via = len(task.via_deg)
    if active.passed > n_via:
        return None
    vital = task.vital[active.passed :] if task.vital else ()
    return replace(
        task, start_deg=None, via_deg=task.via_deg[active.passed :], vital=vital, repeat=1
    )
