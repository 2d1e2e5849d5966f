"""A small process supervisor: each daemon a child in its own process group.

Why process groups: a daemon may start helpers (a pty emulator, a thread pool);
signalling the group reaches all of them.  Why a group of its own: a Ctrl-C in the
terminal reaches only `workcell up`, which then stops the daemons in a safe order (the
controller first, so it parks while the sim still answers).  Stopping sends SIGTERM to
the group, waits `stop_timeout_s`, then SIGKILLs it.

And if the supervisor itself is killed outright (SIGKILL, a crash), each child gets
SIGTERM from the kernel (Linux `PR_SET_PDEATHSIG`, set by a two-line launcher before
the daemon's own interpreter starts), so nothing is left running either way.

A child that exits without being asked to is restarted, as compose's `restart:
unless-stopped` does: after `RestartPolicy.first_delay_s` (0.5 s), doubling with each
quick death up to `max_delay_s` (10 s), back to the first delay once a run has lasted
`reset_after_s` (10 s, Docker's figure).  Whatever the exit status: a daemon of the cell
exits only when told to.  Each restart is announced on the sink and kept in
`Child.restarts`.  `stop()` (and a `signal(..., restart=False)`, the tests' deliberate kill)
leaves the child down until the next `start()`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

LineSink = Callable[[str, str], None]
"""Receives (child name, one line of its output)."""


_PR_SET_PDEATHSIG = 1
_GUARD = (
    "import ctypes, os, signal, sys\n"
    "if sys.platform.startswith('linux'):\n"
    f"    ctypes.CDLL(None, use_errno=True).prctl({_PR_SET_PDEATHSIG}, signal.SIGTERM)\n"
    "if os.getppid() != int(sys.argv[1]):\n"  # the supervisor died before prctl took effect
    "    sys.exit(1)\n"
    "if int(sys.argv[2]):\n"
    "    try:\n"
    "        os.nice(int(sys.argv[2]))\n"
    "    except PermissionError:\n"  # raising priority needs CAP_SYS_NICE: run as we are
    "        print(f'note: cannot change the priority by {sys.argv[2]}', file=sys.stderr)\n"
    "os.execv(sys.argv[3], sys.argv[3:])\n"
)
"""Runs in the fresh child before exec: no threads yet, so prctl is safe (unlike preexec_fn);
it also changes the child's scheduling priority by the niceness it is given (a negative one,
a higher priority, only where the system allows it: CAP_SYS_NICE or root)."""


def workcell_argv(argv: Sequence[str]) -> list[str]:
    """The full command line that runs `workcell ARGV...` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *argv]


def guarded(argv: Sequence[str], niceness: int = 0) -> list[str]:
    """`argv` behind the launcher that asks for SIGTERM when this process dies (and runs it
    `niceness` steps below this process's priority, or above it when negative and allowed)."""
    return [sys.executable, "-c", _GUARD, str(os.getpid()), str(niceness), *argv]


@dataclass(frozen=True, slots=True)
class RestartPolicy:
    """Back-off for restarting a child that died (compose's `restart: unless-stopped`).

    Args:
        first_delay_s: the wait before the first restart (and after a long run).
        max_delay_s: the longest wait; each quick death doubles the previous one up to it.
        reset_after_s: a run this long counts as healthy: the next wait is the first again.
    """

    first_delay_s: float = 0.5
    max_delay_s: float = 10.0
    reset_after_s: float = 10.0

    def __post_init__(self) -> None:
        if not 0 < self.first_delay_s <= self.max_delay_s:
            raise ValueError(
                f"need 0 < first_delay_s <= max_delay_s, got {self.first_delay_s}, "
                f"{self.max_delay_s}"
            )

    def delay_s(self, previous_s: float | None, uptime_s: float) -> float:
        """The wait before restarting a child that ran `uptime_s` after the last wait."""
        if previous_s is None or uptime_s >= self.reset_after_s:
            return self.first_delay_s
        return min(2.0 * previous_s, self.max_delay_s)


@dataclass(frozen=True, slots=True)
class Restart:
    """One unexpected death and the restart it got.

    Args:
        t: wall-clock time of the death.
        status: the exit status (negative: killed by that signal).
        uptime_s: how long that run lasted.
        delay_s: the back-off waited before starting it again.
    """

    t: float
    status: int
    uptime_s: float
    delay_s: float


@dataclass(slots=True)
class Child:
    """One supervised process and what became of it.

    `wanted` is False from a `stop()` or a kill with restart=False until the next
    `start()`: only a wanted child is restarted when it dies.
    """

    name: str
    argv: list[str]
    process: asyncio.subprocess.Process | None = None
    started_t: float = 0.0
    exits: list[int] = field(default_factory=list)
    restarts: list[Restart] = field(default_factory=list)
    wanted: bool = True
    reader: asyncio.Task[None] | None = None
    restarter: asyncio.Task[None] | None = None
    niceness: int = 0

    @property
    def running(self) -> bool:
        """True while the process has not exited."""
        return self.process is not None and self.process.returncode is None


class ProcessSupervisor:
    """Starts, watches and stops named children: `async with ProcessSupervisor(sink) as sup:`.

    Args:
        sink: gets every output line of every child (the console prints them).
        stop_timeout_s: grace period between SIGTERM and SIGKILL.
        env: extra environment for the children.
        policy: how a child that dies is restarted (None: never).
    """

    def __init__(
        self,
        sink: LineSink,
        *,
        stop_timeout_s: float = 10.0,
        env: dict[str, str] | None = None,
        policy: RestartPolicy | None = RestartPolicy(),  # noqa: B008 - frozen, immutable
    ) -> None:
        self._sink = sink
        self.policy = policy
        self.stop_timeout_s = stop_timeout_s
        self._env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.children: dict[str, Child] = {}

    async def __aenter__(self) -> ProcessSupervisor:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop_all()

    async def start(self, name: str, argv: Sequence[str], *, niceness: int = 0) -> Child:
        """Start (or restart) child `name` running the full command line `argv`, `niceness`
        steps below this process's scheduling priority; a restart the policy had scheduled
        is superseded."""
        child = self.children.get(name)
        if child is not None and child.running and not child.wanted:
            # signalled to die (a test's kill): a SIGKILLed group may take a moment to go
            await self.wait(name, self.stop_timeout_s)
        if child is not None and child.running:
            raise RuntimeError(f"{name} is already running (pid {child.process.pid})")  # type: ignore[union-attr]
        if child is None:
            child = self.children[name] = Child(name, list(argv))
        if child.restarter is not None:
            child.restarter.cancel()
            child.restarter = None
        child.argv, child.wanted, child.niceness = list(argv), True, niceness
        await self._spawn(child)
        return child

    async def _spawn(self, child: Child) -> None:
        child.process = await asyncio.create_subprocess_exec(
            *guarded(child.argv, child.niceness),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,
            env=self._env,
        )
        child.started_t = time.time()
        log.info("started %s (pid %s): %s", child.name, child.process.pid, " ".join(child.argv))
        child.reader = asyncio.create_task(
            self._read(child, child.process), name=f"cellup.read.{child.name}"
        )

    async def _read(self, child: Child, process: asyncio.subprocess.Process) -> None:
        """Forward the child's output line by line, then record its exit status (and
        schedule its restart if it died unasked)."""
        assert process.stdout is not None
        async for raw in process.stdout:
            self._sink(child.name, raw.decode(errors="replace").rstrip())
        code = await process.wait()
        child.exits.append(code)
        self._sink(child.name, f"exited with status {code}")
        if child.wanted and self.policy is not None:
            # What the dead daemon started (a pty helper) must not outlive it into the next run.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            uptime_s = time.time() - child.started_t
            previous = child.restarts[-1].delay_s if child.restarts else None
            delay_s = self.policy.delay_s(previous, uptime_s)
            child.restarts.append(Restart(time.time(), code, uptime_s, delay_s))
            self._sink(
                child.name,
                f"died unexpectedly after {uptime_s:.1f} s: restart {len(child.restarts)} "
                f"in {delay_s:g} s",
            )
            child.restarter = asyncio.create_task(
                self._restart_later(child, delay_s), name=f"cellup.restart.{child.name}"
            )

    async def _restart_later(self, child: Child, delay_s: float) -> None:
        try:
            await asyncio.sleep(delay_s)
            if not child.wanted or child.running:
                return
            await self._spawn(child)
            self._sink(child.name, f"restarted (pid {child.process.pid})")  # type: ignore[union-attr]
        except OSError as err:  # the program is gone: nothing to restart
            self._sink(child.name, f"could not be restarted: {err}")
        finally:
            if child.restarter is asyncio.current_task():
                child.restarter = None

    def signal(self, name: str, sig: int, *, restart: bool = True) -> None:
        """Send `sig` to the process group of child `name` (tests kill daemons this way).

        Args:
            restart: False: if it dies of it, it stays down until the next `start()` (a test
                that restarts it itself); True: the restart policy applies, as to a crash.
        """
        child = self.children[name]
        child.wanted = child.wanted and restart
        if child.running:
            assert child.process is not None
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.process.pid, sig)

    async def wait(self, name: str, timeout_s: float) -> int:
        """Wait for child `name` to exit and its output to drain; its exit status."""
        child = self.children[name]
        assert child.process is not None and child.reader is not None
        async with asyncio.timeout(timeout_s):
            code = await child.process.wait()
            await asyncio.shield(child.reader)
        return code

    async def stop(self, name: str) -> int | None:
        """SIGTERM the child's group, wait, then SIGKILL; its exit status (None: never started)."""
        child = self.children.get(name)
        if child is None or child.process is None:
            return None
        child.wanted = False
        if child.restarter is not None:  # a restart waiting out its back-off: not any more
            child.restarter.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await child.restarter
            child.restarter = None
        if child.running:
            self.signal(name, signal.SIGTERM)
            try:
                return await self.wait(name, self.stop_timeout_s)
            except TimeoutError:
                log.warning("%s ignored SIGTERM for %.1f s: killing it", name, self.stop_timeout_s)
                self.signal(name, signal.SIGKILL)
        code = await self.wait(name, self.stop_timeout_s)
        # The leader has gone; make sure nothing it started survives it.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.process.pid, signal.SIGKILL)
        return code

    async def stop_all(self, order: Sequence[str] | None = None) -> dict[str, int | None]:
        """Stop children one by one, `order` first (default: reverse start order)."""
        names = list(order or ()) + [n for n in reversed(self.children) if n not in (order or ())]
        return {name: await self.stop(name) for name in names}


@contextlib.asynccontextmanager
async def busy_cores() -> AsyncIterator[None]:
    """One busy process per core while the context is open (the `cpu-load` of the fault
    campaign and of `workcell bench`): what else runs on a loaded machine."""
    async with ProcessSupervisor(lambda name, text: None, stop_timeout_s=2.0) as loads:
        for i in range(os.cpu_count() or 1):
            await loads.start(f"load-{i}", [sys.executable, "-c", "while True: pass"])
        yield
