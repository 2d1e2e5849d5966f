"""The Overseer (§3.3, fig 3.11): hands paths to the controller and watches them being followed.

It owns the planner daemon's state and reacts to five streams and two liveliness tokens:

* vision: SOF / BLOCKED… / EOF transfers build a new `WorldModel` (swapped atomically —
  one reference assignment on the loop); ENVIRONMENT-CHANGED and every changed world model
  trigger a re-plan of the active task from the arm's current configuration;
* vision's liveliness (world continuity, docs/ARCHITECTURE.md §6a): until the first transfer from
  vision, and again from the moment vision's token goes (its puts may be lost from then
  on), the planner has no world model from vision: it refuses tasks with that reason and
  sends WORLD-REQUEST to vision once a `world_request_s` while vision is there;
* the controller's liveliness: while it is gone the arm's configuration is unknown (tasks
  are refused); at its first STATE back (not calibrating) the active task is re-planned
  from there, since the controller held or stopped meanwhile and waits for a new locus;
* operator: TASK → feasibility → plan → TASK-RESULT to the sender and a locus to the
  controller (SOF / TRAJECTORY… / EOF); after a task's last repetition, the way home
  (`home_deg`, where the controller's idle task starts) is planned and sent the same way,
  as task 0;
* controller: STATE (the arm's configuration), NEW-DEMAND (markers for the Peak Detector),
  VIA-POINT (the end of a repetition: §7.3 adaption and the next repetition), COLLISION;
* motor currents: the Peak Detector; a collision sends STOP (§7.4 a).

Planning runs in a worker thread (`asyncio.to_thread`) so the loop keeps serving the bus.
Bad input is logged, counted in `stats` and changes nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from protocol.bus import Bus, Envelope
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
)
from protocol.transfer import TransferReceiver, decode_blocked, encode_locus
from services.planner.adapter import CurrentAdapter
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


@dataclass
class ActiveTask:
    """The task being executed: what was asked, the plan in force, and what is learned."""

    task: Task
    sender: str | None  # who to answer (None: the planner's own way home)
    plan: TaskPlan
    path_id: int
    locus_moves: int
    task_moves: tuple[int, ...]  # locus move number that ends at each task point (after the first)
    adapter: CurrentAdapter
    repetitions_done: int = 0
    start_deg: Q | None = None
    passed: int = 0  # task points (via points, GOAL) the arm has passed
    passed_base: int = 0  # ... before the current locus began


@dataclass
class OverseerStats:
    """Counters the daemon logs and tests read."""

    worlds: int = 0
    plans: int = 0
    loci: int = 0
    refused: int = 0
    stops: int = 0
    lut_changes: int = 0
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
        self.detector = PeakDetector(cfg.peaks)
        self._receiver = TransferReceiver(CONTENT_BLOCKED)
        self._replan = asyncio.Event()
        self._path_ids = 0
        self._demand_move = -1
        self.world_changed = asyncio.Condition()
        """Notified when a world model arrives or vision's liveliness changes."""
        self._env_pending = False
        self.world_missing: str | None = NO_WORLD_YET
        """Why there is no world model from vision to plan in (None: there is one)."""
        self._vision_alive = False
        self._arm_resync = False
        """The controller was lost: re-plan the active task at its first STATE back."""

    def _reject(self, reason: str, detail: object) -> None:
        self.stats.rejected[reason] += 1
        log.warning("rejected input (%s): %s", reason, detail)

    # ----------------------------------------------------------------- vision

    async def run_vision(self) -> None:
        """Transfers of BLOCKED units and ENVIRONMENT-CHANGED from vision."""
        codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE, Code.ENVIRONMENT_CHANGED)
        async with self.bus.subscribe(*codes, sender="vision", maxsize=4096) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    if isinstance(env.message, EnvironmentChanged):
                        log.info("environment changed (%s): re-planning", env.message.reason)
                        self._env_pending = True  # vision's new world model is on its way
                        self._replan.set()
                        continue
                    body = self._receiver.offer(env.message, env.key.sender)
                    if body is not None:
                        await self._apply_transfer(body)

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
        async with self.world_changed:
            self._env_pending = False
            self.world_missing = None
            self.world_changed.notify_all()
        if changed:
            self._replan.set()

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

    # ----------------------------------------------------------------- tasks

    async def run_tasks(self) -> None:
        """TASK messages from anyone (the operator's `workcell task`)."""
        async with self.bus.subscribe(Code.TASK, maxsize=64) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    await self._on_task(env)

    async def _on_task(self, env: Envelope) -> None:
        task = env.message
        assert isinstance(task, Task)
        await self._begin(task, env.key.sender)

    async def _begin(self, task: Task, sender: str | None) -> None:
        """Plan a task from where the arm is and send its first locus; answer `sender`
        (None for the planner's own way home: nobody to answer)."""
        try:
            if self.world_missing is not None:
                raise Infeasible(f"{self.world_missing}: not planning blind (asked vision for it)")
            planner = TaskPlanner(self.cfg, self.world)
            plan = await asyncio.to_thread(planner.plan, task, self.current_deg)
        except (Infeasible, NoPath) as err:
            self.stats.refused += 1
            log.info("task %d refused: %s", task.task_id, err)
            await self._send(sender, TaskResult(task.task_id, False, str(err)))
            return
        # A repetition starts where this plan started: the arm's configuration as planned,
        # i.e. clipped into the joint limits (a servo overshoot past a limit reads 180.01°).
        start = _q(plan.path_deg[0]) if task.start_deg is None else task.start_deg
        vital = tuple(task.vital) if task.vital else (True,) * (len(task.via_deg) + 1)
        active = ActiveTask(
            task, sender, plan, 0, 0, (), CurrentAdapter(vital, self.cfg.adaption), 0, start
        )
        self.active = active
        await self._send_plan(active, plan)
        await self._send(
            sender,
            TaskResult(
                task.task_id,
                True,
                "",
                tuple(_q(p) for p in plan.path_deg),
                plan.motion_time_s,
                plan.plan_ms,
            ),
        )

    async def _send_plan(self, active: ActiveTask, plan: TaskPlan, passed: int = 0) -> bool:
        """Send a plan of `active` as the controller's next locus, with the flag bytes the
        adapter learned; only while `active` is still the active task (planning awaits a
        worker thread, and meanwhile a new task, a collision or the task's end may have
        replaced it: a stale plan must not reach the controller).  True if sent.

        Args:
            passed: task points already behind the arm (a re-plan covers only the rest).
        """
        if self.active is not active:
            log.info("plan for task %d dropped: no longer the active task", active.task.task_id)
            return False
        self._path_ids += 1
        locus = plan.locus(self._path_ids, self.cfg.intermediate_step_deg)
        ends = plan.task_moves(self.cfg.intermediate_step_deg)[plan.lead :]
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
        return True

    async def run_replan(self) -> None:
        """Re-plan the active task whenever the world changes (coalescing bursts)."""
        while True:
            await self._replan.wait()
            self._replan.clear()
            if self._env_pending:
                await self._await_world()
                self._replan.clear()  # the transfer waited for asked for this same re-plan
            active = self.active
            if active is None or self.current_deg is None:
                continue
            if self.world_missing is not None:
                # The world model from vision arrives as a transfer, which re-plans.
                log.info("re-plan of task %d waits for vision's world", active.task.task_id)
                continue
            remaining = _remaining(active)
            if remaining is None:
                continue  # the GOAL is reached; nothing left to re-plan
            planner = TaskPlanner(self.cfg, self.world)
            try:
                plan = await asyncio.to_thread(planner.plan, remaining, self.current_deg)
            except (Infeasible, NoPath) as err:
                # No locus: the controller keeps holding (ENVIRONMENT-CHANGED hold). The task
                # stays active, so the next world model (the obstacle moving on) re-plans it.
                self.stats.refused += 1
                log.warning("re-plan of task %d failed, holding: %s", active.task.task_id, err)
                if self.active is active:
                    await self._send(
                        active.sender,
                        TaskResult(active.task.task_id, False, f"re-plan failed, holding: {err}"),
                    )
                continue
            await self._send_plan(active, plan, active.passed)

    async def _await_world(self) -> None:
        """After ENVIRONMENT-CHANGED, plan in the world vision is sending, not the stale one
        (a stale locus could cross the new obstacle); give up waiting after `world_wait_s`."""
        try:
            async with asyncio.timeout(self.cfg.world_wait_s), self.world_changed:
                await self.world_changed.wait_for(lambda: not self._env_pending)
        except TimeoutError:
            log.warning(
                "no world model within %.1f s of ENVIRONMENT-CHANGED: re-planning in the last one",
                self.cfg.world_wait_s,
            )
            self._env_pending = False

    # ----------------------------------------------------------------- controller

    async def run_controller(self) -> None:
        """STATE, NEW-DEMAND, VIA-POINT and COLLISION from the controller."""
        codes = (Code.STATE, Code.NEW_DEMAND, Code.VIA_POINT, Code.COLLISION)
        async with self.bus.subscribe(*codes, sender="controller", maxsize=1024) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    msg = env.message
                    if isinstance(msg, State):
                        self.current_deg = msg.q_deg
                        if self._arm_resync and msg.mode != ArmMode.CALIBRATING:
                            self._arm_resync = False
                            if self.active is not None:
                                log.info(
                                    "controller back at %s: re-planning task %d from there",
                                    msg.q_deg,
                                    self.active.task.task_id,
                                )
                                self._replan.set()
                    elif isinstance(msg, NewDemand):
                        self.detector.new_demand(msg.move, msg.t)
                        self._demand_move = (
                            msg.move if self.active and msg.path_id == self.active.path_id else -1
                        )
                    elif isinstance(msg, ViaPoint):
                        self.current_deg = msg.q_deg
                        await self._on_via_point(msg)
                    elif isinstance(msg, Collision):
                        await self._on_collision(msg)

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
                    self._arm_resync = True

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
        planner = TaskPlanner(self.cfg, self.world)
        try:
            plan = await asyncio.to_thread(planner.plan, again, self.current_deg)
        except (Infeasible, NoPath) as err:
            if self.active is active:
                self.active = None
                await self._send(
                    active.sender,
                    TaskResult(active.task.task_id, False, f"repetition failed: {err}"),
                )
            return
        if not await self._send_plan(active, plan):
            return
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

    async def _on_collision(self, msg: Collision) -> None:
        log.warning("collision reported by %s on joint %d: %s", msg.detector, msg.joint, msg.reason)
        active, self.active = self.active, None  # ended before the await, not after it
        if active is not None:
            await self._send(
                active.sender, TaskResult(active.task.task_id, False, f"collision: {msg.reason}")
            )

    # ----------------------------------------------------------------- currents

    async def run_currents(self) -> None:
        """Motor currents → Peak Detector → transient markers and collision STOPs."""
        async with self.bus.subscribe(Code.MOTOR_CURRENTS, maxsize=256) as inbox:
            async for env in inbox:
                with self.bus.guard(env):
                    msg = env.message
                    assert isinstance(msg, MotorCurrents)
                    try:
                        events = self.detector.feed(msg.t0, msg.rate_hz, msg.samples)
                    except ValueError as err:
                        self._reject("bad motor currents", err)
                        continue
                    for e in events:
                        if (
                            e.kind == "transient"
                            and self.active is not None
                            and self._demand_move >= 0
                        ):
                            self.active.adapter.marker(
                                _task_move(self.active, self._demand_move), e.joint, e.marker
                            )
                        elif e.kind == "collision" and (
                            e.reason == "level" or self.cfg.stop_on_unexpected_transient
                        ):
                            self.stats.stops += 1
                            await self._send(
                                "controller",
                                Stop(f"peak detector: joint {e.joint} {e.reason} at t={e.t:.3f}"),
                            )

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


def _q(p: np.ndarray) -> Q:
    return (float(p[0]), float(p[1]), float(p[2]))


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
