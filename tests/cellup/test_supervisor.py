"""The supervisor on real child processes: output, SIGTERM, SIGKILL after the grace, no
orphans, restarts with back-off after an unexpected death."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys

import pytest

from services.cellup.supervisor import ProcessSupervisor, RestartPolicy
from tests.waiting import wait_until

GRANDPARENT = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print("grandchild", child.pid, flush=True)
time.sleep(60)
"""

STUBBORN = """
import signal, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ready", flush=True)
time.sleep(60)
"""

POLITE = """
import signal, sys, time
def bye(*_): print("parking", flush=True); sys.exit(0)
signal.signal(signal.SIGTERM, bye)
print("ready", flush=True)
time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it is reaped by init once the group is gone.
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split()[2] != "Z"


class Lines:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []
        self.changed = asyncio.Event()

    def __call__(self, name: str, line: str) -> None:
        self.lines.append((name, line))
        self.changed.set()

    async def wait_for(self, text: str) -> str:
        async with asyncio.timeout(10):
            while True:
                for _, line in self.lines:
                    if text in line:
                        return line
                self.changed.clear()
                await self.changed.wait()


async def test_sigterm_then_exit_status_and_output() -> None:
    lines = Lines()
    async with ProcessSupervisor(lines, stop_timeout_s=5) as sup:
        await sup.start("polite", [sys.executable, "-c", POLITE])
        await lines.wait_for("ready")
        assert await sup.stop("polite") == 0
    assert ("polite", "parking") in lines.lines
    assert ("polite", "exited with status 0") in lines.lines


async def test_a_child_that_ignores_sigterm_is_killed_after_the_grace() -> None:
    lines = Lines()
    async with ProcessSupervisor(lines, stop_timeout_s=0.5) as sup:
        await sup.start("stubborn", [sys.executable, "-c", STUBBORN])
        await lines.wait_for("ready")
        assert await sup.stop("stubborn") == -signal.SIGKILL


async def test_no_orphans_the_whole_process_group_goes() -> None:
    lines = Lines()
    async with ProcessSupervisor(lines, stop_timeout_s=2) as sup:
        await sup.start("parent", [sys.executable, "-c", GRANDPARENT])
        grandchild = int((await lines.wait_for("grandchild")).split()[1])
        assert _alive(grandchild)
    await wait_until(lambda: not _alive(grandchild), what="the grandchild gone")


async def test_restart_after_a_kill() -> None:
    lines = Lines()
    async with ProcessSupervisor(lines, stop_timeout_s=2) as sup:
        await sup.start("p", [sys.executable, "-c", POLITE])
        await lines.wait_for("ready")
        sup.signal("p", signal.SIGKILL, restart=False)  # the test restarts it itself
        assert await sup.wait("p", 5) == -signal.SIGKILL
        assert sup.children["p"].restarter is None and not sup.children["p"].restarts
        await sup.start("p", [sys.executable, "-c", POLITE.replace("ready", "ready again")])
        await lines.wait_for("ready again")
        assert sup.children["p"].running
    assert sup.children["p"].exits == [-signal.SIGKILL, 0]


SUPERVISOR_THEN_HANG = """
import asyncio, sys
import pytest

from services.cellup.supervisor import RestartPolicy, ProcessSupervisor

CHILD = "import os, time; print('pid', os.getpid(), flush=True); time.sleep(60)"

async def main():
    sup = ProcessSupervisor(lambda name, line: print(name, line, flush=True))
    await sup.start("child", [sys.executable, "-c", CHILD])
    await asyncio.Event().wait()  # hang until killed

asyncio.run(main())
"""


async def test_children_go_when_the_supervisor_is_killed_outright() -> None:
    parent = await asyncio.create_subprocess_exec(
        sys.executable, "-c", SUPERVISOR_THEN_HANG, stdout=asyncio.subprocess.PIPE
    )
    assert parent.stdout is not None
    async with asyncio.timeout(20):
        line = (await parent.stdout.readline()).decode()
    child = int(line.split()[-1])
    assert _alive(child)
    gone = asyncio.Event()
    pidfd = os.pidfd_open(child)  # readable once the child has exited
    asyncio.get_running_loop().add_reader(pidfd, gone.set)
    try:
        parent.kill()  # SIGKILL: no clean-up code of the supervisor runs
        await parent.wait()
        async with asyncio.timeout(10):
            await gone.wait()
    finally:
        asyncio.get_running_loop().remove_reader(pidfd)
        os.close(pidfd)


CRASHING = """
import os, sys
print("run", os.getpid(), flush=True)
sys.exit(3)
"""


async def test_a_child_that_keeps_dying_is_restarted_with_back_off() -> None:
    lines = Lines()
    policy = RestartPolicy(first_delay_s=0.05, max_delay_s=0.2, reset_after_s=30.0)
    async with ProcessSupervisor(lines, stop_timeout_s=2, policy=policy) as sup:
        await sup.start("crasher", [sys.executable, "-c", CRASHING])
        await lines.wait_for("restart 5 in")
        child = sup.children["crasher"]
        delays = [r.delay_s for r in child.restarts[:5]]
        assert delays == [0.05, 0.1, 0.2, 0.2, 0.2]
        assert all(r.status == 3 for r in child.restarts)
        assert len({line for name, line in lines.lines if line.startswith("run")}) >= 5
        await sup.stop("crasher")  # stopped: no restart after this
        assert child.restarter is None and not child.wanted
        restarts = len(child.restarts)
    assert len(child.restarts) == restarts


async def test_a_killed_daemon_is_restarted_unless_the_kill_says_otherwise() -> None:
    lines = Lines()
    async with ProcessSupervisor(lines, stop_timeout_s=2, policy=RestartPolicy(0.1)) as sup:
        await sup.start("p", [sys.executable, "-c", POLITE.replace("ready", "ready 1")])
        await lines.wait_for("ready 1")
        first = sup.children["p"].process
        sup.signal("p", signal.SIGKILL)  # a crash, as far as the supervisor knows
        await lines.wait_for("restarted (pid")
        child = sup.children["p"]
        assert child.running and child.process is not first
        assert [(r.status, r.delay_s) for r in child.restarts] == [(-signal.SIGKILL, 0.1)]
        assert any("died unexpectedly" in line for _, line in lines.lines)
        sup.signal("p", signal.SIGKILL, restart=False)
        assert await sup.wait("p", 5) == -signal.SIGKILL
        assert child.restarter is None and not child.running and len(child.restarts) == 1
    assert child.exits == [-signal.SIGKILL, -signal.SIGKILL]


def test_the_back_off_doubles_up_to_the_limit_and_resets_after_a_long_run() -> None:
    policy = RestartPolicy()  # 0.5 s doubling to 10 s, reset after 10 s up
    delays = [policy.delay_s(None, 0.1)]
    for _ in range(6):
        delays.append(policy.delay_s(delays[-1], 1.0))
    assert delays == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    assert policy.delay_s(10.0, 10.0) == 0.5
    with pytest.raises(ValueError, match="first_delay_s"):
        RestartPolicy(first_delay_s=0.0)


def _may_raise_priority() -> bool:
    """Whether this process may lower its niceness (root or CAP_SYS_NICE), tried in a child."""
    probe = "import os, sys\ntry:\n    os.nice(-1)\nexcept PermissionError:\n    sys.exit(1)"
    return subprocess.run([sys.executable, "-c", probe], check=False).returncode == 0


@pytest.mark.parametrize("niceness", [3, -3])
async def test_a_child_runs_at_the_niceness_it_is_given_where_allowed(niceness: int) -> None:
    """Above the rest of the machine (the controller, the sim) only where the system allows it;
    elsewhere the child runs as it is, with a note, and does not fail."""
    lines = Lines()
    mine = os.nice(0)
    async with ProcessSupervisor(lines, stop_timeout_s=5) as sup:
        await sup.start(
            "nice", [sys.executable, "-c", "import os; print('at', os.nice(0))"], niceness=niceness
        )
        line = await lines.wait_for("at ")
    allowed = niceness > 0 or _may_raise_priority()
    assert line == f"at {mine + niceness if allowed else mine}"
    if not allowed:
        assert any("cannot change the priority" in text for _, text in lines.lines)
