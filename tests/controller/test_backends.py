"""The controller daemon as a process, through the sim daemon (Zenoh) and the serial bridge (pty).

Real processes, real zenoh sessions on loopback, a real pseudo-terminal: the test is
the planner (it sends the fig 7.6 locus as a transfer) and checks the path ends within
the goal tolerance, then sends SIGTERM to both daemons and expects exit code 0.
"""

from __future__ import annotations

import asyncio
import signal
from contextlib import AsyncExitStack
from pathlib import Path

import numpy as np
import pytest

from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import CONTENT_TRAJECTORY, Q, State, ViaPoint
from protocol.transfer import encode_locus
from protocol.transport.zenoh import ZenohTransport
from tests.controller.helpers import CPD, FIG_7_6, locus
from tests.processes import workcell_process

TIMEOUT_S = 40.0
SCENARIO = "seed = 5\n[camera]\nfps = 2\n[plant.joints]\nrandom_zero = false\n"


daemon = workcell_process


async def follow_fig_7_6(
    tcp_port: int,
    tmp_path: Path,
    serial: bool,
    lockstep: bool = True,
    path: tuple[Q, ...] = FIG_7_6,
    start_deg: Q | None = None,
) -> None:
    scenario = tmp_path / "sc.toml"
    start = "" if start_deg is None else f"[plant]\nstart_deg = {list(start_deg)}\n"
    scenario.write_text(SCENARIO + start)
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    bus_args = ["--mode", "client", "--connect", endpoint]
    timing = ["--lockstep", "--lockstep-dt", "0.01"] if lockstep else []
    sim_args = ["--scenario", str(scenario), *timing, *bus_args]
    async with AsyncExitStack() as stack:
        await stack.enter_async_context(ZenohTransport("router", listen=[endpoint]))
        t = await stack.enter_async_context(ZenohTransport("client", connect=[endpoint]))
        planner = Bus(t, party="planner")
        states = await stack.enter_async_context(
            planner.subscribe(Code.STATE, sender="controller", latest_only=True, maxsize=4)
        )
        vias = await stack.enter_async_context(
            planner.subscribe(Code.VIA_POINT, sender="controller")
        )
        sim = await stack.enter_async_context(
            daemon("sim", sim_args + (["--serial-g64"] if serial else []), tmp_path / "sim.log")
        )
        if serial:
            assert sim.stdout is not None
            async with asyncio.timeout(TIMEOUT_S):
                device = (await sim.stdout.readline()).decode().strip()
            assert device.startswith("/dev/pts/")
            g64 = f"serial://{device}?baud=115200"
        else:
            g64 = f"zenoh:?mode=client&connect={endpoint}"
        pace = ["--unthrottled"] if lockstep else []
        ctl_args = ["--g64", g64, "--no-calibrate", "--no-idle", *pace, *bus_args]
        ctl = await stack.enter_async_context(
            daemon("controller", ctl_args, tmp_path / "controller.log")
        )
        async with asyncio.timeout(TIMEOUT_S):
            first = (await anext(states)).message  # the controller is up and cycling
            assert isinstance(first, State)
            await planner.send_transfer(
                "controller", CONTENT_TRAJECTORY, encode_locus(locus(21, path))
            )
            passed = [(await anext(vias)).message for _ in path]
        assert [v.move for v in passed] == list(range(len(path)))  # type: ignore[attr-defined]
        final = passed[-1]
        assert isinstance(final, ViaPoint) and final.path_id == 21
        error_counts = np.rint(np.multiply(final.q_deg, CPD)) - np.rint(np.multiply(path[-1], CPD))
        assert np.max(np.abs(error_counts)) <= 4
        for name, proc in (("controller", ctl), ("sim", sim)):
            proc.send_signal(signal.SIGTERM)
            code = await asyncio.wait_for(proc.wait(), TIMEOUT_S)
            assert code == 0, (tmp_path / f"{name}.log").read_text()[-3000:]
        log = (tmp_path / "controller.log").read_text()
        assert "DACs at zero drive" in log and "controller stopped" in log


@pytest.mark.slow
async def test_fig_7_6_path_through_the_sim_daemon_over_zenoh(
    tcp_port: int, tmp_path: Path
) -> None:
    await follow_fig_7_6(tcp_port, tmp_path, serial=False)


@pytest.mark.slow
async def test_fig_7_6_path_through_the_serial_bridge_on_a_pty(
    tcp_port: int, tmp_path: Path
) -> None:
    await follow_fig_7_6(tcp_port, tmp_path, serial=True)


@pytest.mark.slow
async def test_fig_7_6_path_in_real_time_through_the_sim_daemon(
    tcp_port: int, tmp_path: Path
) -> None:
    await follow_fig_7_6(tcp_port, tmp_path, serial=False, lockstep=False)


@pytest.mark.slow
async def test_demo_moves_settle_in_real_time_through_the_sim_daemon(
    tcp_port: int, tmp_path: Path
) -> None:
    """Real time, the §6.6 task: writing the drive one period late made it chatter at the goal."""
    demo = ((150.0, 5.0, 100.0), (30.0, 5.0, 100.0))
    await follow_fig_7_6(
        tcp_port, tmp_path, serial=False, lockstep=False, path=demo, start_deg=demo[1]
    )
