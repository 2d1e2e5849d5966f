"""Controller benchmark: servo-loop jitter per backend; the §7.5 fig 7.6 path before/after adaption.

    .venv/bin/python bench/controller_bench.py [--seconds 5] [--skip-daemons]

1. The fixed-rate loop (100 Hz by default) run in real time for a few seconds through
   each register-map backend — the in-process plant, the sim daemon over Zenoh (a
   `workcell sim --lockstep` process behind an embedded router), and the serial bridge
   on a pseudo-terminal (`workcell sim --serial-g64`, 115200 baud line model) — printing
   the cycle interval p50/p99, the worst deviation from the period, the overruns, and
   the bus-cycle round trip.
2. The fig 7.6 path (§7.5) through the whole controller daemon against the in-process
   plant (lock-step, simulated time): with the optimum tables, then after the §7.3
   LUT changes (irregular stop where a joint turns back, irrelevant stop where it runs
   on), next to the dissertation's 7.2 s → 6.2 s.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import socket
import sys
import time
from collections.abc import AsyncIterator, Sequence
from contextlib import AsyncExitStack, asynccontextmanager
from pathlib import Path

import numpy as np

from protocol.bus import Bus
from protocol.g64 import RegisterMap, open_register_map
from protocol.messages import CONTENT_TRAJECTORY, LutChange, MoveFlags, NewDemand, Q, ViaPoint
from protocol.transfer import Locus, LocusMove, encode_locus
from protocol.transport.memory import MemoryTransport
from protocol.transport.zenoh import ZenohTransport
from services.controller.app import ControllerApp
from services.controller.config import ControllerConfig
from sim.params import JointRangeParams, PlantParams
from sim.plant import Plant
from sim.registers import PlantRegisterMap

ROOT = Path(__file__).resolve().parents[1]
FIG_7_6: tuple[Q, ...] = ((100.0, 0.0, 140.0), (50.0, 45.0, 100.0), (0.0, 90.0, 180.0))
PARK: Q = (0.0, 0.0, 180.0)
SCENARIO = "seed = 5\n[camera]\nfps = 2\n[plant.joints]\nrandom_zero = false\n"


def bench_config() -> ControllerConfig:
    """Defaults, without calibration, park or idle task (the benchmark starts at park)."""
    cfg = ControllerConfig()
    return dataclasses.replace(
        cfg,
        idle=dataclasses.replace(cfg.idle, enabled=False),
        calibration=dataclasses.replace(cfg.calibration, enabled=False, park=False),
    )


class TimedMap(RegisterMap):
    """Wraps a register map to time each bus cycle (the round trip)."""

    def __init__(self, inner: RegisterMap) -> None:
        self.inner = inner
        self.trips_s: list[float] = []

    async def read(self, addresses: Sequence[int]) -> bytes:
        return await self.inner.read(addresses)

    async def write(self, values: dict[int, int]) -> None:  # type: ignore[override]
        await self.inner.write(values)

    async def exchange(self, values: dict[int, int], addresses: Sequence[int]) -> bytes:  # type: ignore[override]
        t0 = time.perf_counter()
        data = await self.inner.exchange(values, addresses)
        self.trips_s.append(time.perf_counter() - t0)
        return data


async def loop_jitter(name: str, regmap: RegisterMap, seconds: float) -> str:
    """Run the controller in real time on `regmap` for `seconds`; one result row."""
    cfg = bench_config()
    timed = TimedMap(regmap)
    async with MemoryTransport(f"bench-{name}") as t:
        app = ControllerApp(cfg, Bus(t, party="controller"), timed, throttled=True)
        task = asyncio.create_task(app.run(), name=f"bench.controller.{name}")
        await asyncio.sleep(seconds)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    period_ms = cfg.servo.period_s * 1e3
    iv = np.array(app.clock.intervals_s)[5:] * 1e3
    trips = np.array(timed.trips_s[5:]) * 1e3
    p50, p99 = np.percentile(iv, [50, 99])
    worst = np.max(np.abs(iv - period_ms))
    t50, t99 = np.percentile(trips, [50, 99])
    return (
        f"| {name} | {cfg.servo.rate_hz:.0f} Hz | {len(iv)} | {p50:.2f} | {p99:.2f} "
        f"| {worst:.2f} | "
        f"{app.clock.overruns} | {t50:.2f} | {t99:.2f} |"
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@asynccontextmanager
async def sim_daemon(
    tmp: Path, serial: bool
) -> AsyncIterator[tuple[str, asyncio.subprocess.Process]]:
    """A router and `workcell sim --lockstep` (optionally --serial-g64); yields the --g64 URL."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scenario = tmp / "bench-scenario.toml"
    scenario.write_text(SCENARIO)
    args = ["--scenario", str(scenario), "--lockstep", "--lockstep-dt", "0.01"]
    args += ["--mode", "client", "--connect", endpoint] + (["--serial-g64"] if serial else [])
    async with AsyncExitStack() as stack:
        await stack.enter_async_context(ZenohTransport("router", listen=[endpoint]))
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "services.cli", "sim", *args,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
        )  # fmt: skip
        try:
            if serial:
                assert proc.stdout is not None
                async with asyncio.timeout(30):
                    device = (await proc.stdout.readline()).decode().strip()
                url = f"serial://{device}?baud=115200"
            else:
                url = f"zenoh:?mode=client&connect={endpoint}"
            yield url, proc
        finally:
            if proc.returncode is None:
                proc.terminate()
            await proc.wait()


def adaption(path: tuple[Q, ...], start: Q) -> list[tuple[int, int, MoveFlags]]:
    """The §7.3 LUT changes for a path: per non-final move and joint, how the joint goes on.

    A joint that restarts in the same direction gets the irrelevant-stop table, one
    that turns back the irregular-stop (low-gain) table; a joint that does not move
    keeps the optimum one.  This is what the planner's adapter concludes from the
    current transients (§7.3); here it is read off the geometry.
    """
    q = np.array((start, *path))
    d = np.sign(np.diff(q, axis=0))
    changes = []
    for m in range(len(path) - 1):
        for j in range(3):
            if d[m, j] == 0 or d[m + 1, j] == 0:
                continue
            flags = MoveFlags.CHANGE_LUT
            if d[m, j] == d[m + 1, j]:
                flags |= MoveFlags.IRRELEVANT
            changes.append((m, j, flags))
    return changes


async def fig_7_6(adapt: bool, low_gain: float | None = None) -> tuple[float, float, float]:
    """Fig 7.6 from park: motion time, worst goal error (counts), how far the base went (°)."""
    cfg = bench_config()
    if low_gain is not None:
        cfg = dataclasses.replace(
            cfg, strategy=dataclasses.replace(cfg.strategy, low_gain=low_gain)
        )
    base_max = [0.0]
    plant = Plant(
        dataclasses.replace(PlantParams(), joints=JointRangeParams(random_zero=False)), seed=1
    )
    regmap = PlantRegisterMap(plant, lockstep_dt_s=cfg.servo.period_s)
    hub = f"bench-fig76-{adapt}"
    async with MemoryTransport(hub) as tc, MemoryTransport(hub) as tp:
        planner = Bus(tp, party="planner")
        async with planner.subscribe(NewDemand.code, ViaPoint.code, sender="controller") as inbox:
            app = ControllerApp(
                cfg,
                Bus(tc, party="controller"),
                regmap,
                throttled=False,
                on_cycle=lambda sup: base_max.__setitem__(0, max(base_max[0], sup.q_deg[0])),
            )
            task = asyncio.create_task(app.run(), name="bench.controller.fig76")
            await app.ready.wait()
            flags = (
                [MoveFlags.NONE, MoveFlags.NONE, MoveFlags.VITAL]
                if adapt
                else [MoveFlags.VITAL] * 3
            )
            moves = tuple(LocusMove(q, f) for q, f in zip(FIG_7_6, flags, strict=True))
            await planner.send_transfer(
                "controller", CONTENT_TRAJECTORY, encode_locus(Locus(76, moves))
            )
            if adapt:
                for move, joint, f in adaption(FIG_7_6, PARK):
                    await planner.send("controller", LutChange(move, f, joint))
            t_start = t_end = 0.0
            async with asyncio.timeout(60):
                async for env in inbox:
                    msg = env.message
                    if isinstance(msg, NewDemand) and msg.path_id == 76 and msg.move == 0:
                        t_start = msg.t
                    if isinstance(msg, ViaPoint) and msg.path_id == 76 and msg.move == 2:
                        t_end = msg.t
                        break
            error = np.max(
                np.abs(app.supervisor.counts - np.rint(np.multiply(FIG_7_6[-1], (80, 83, 80))))
            )
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
    return t_end - t_start, float(error), base_max[0]


async def main(seconds: float, skip_daemons: bool) -> None:
    print("## Servo loop period (real time)\n")
    print(
        "| backend | rate | cycles | interval p50 ms | p99 ms | worst |Δ| ms | overruns "
        "| bus trip p50 ms | p99 ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    plant = Plant(
        dataclasses.replace(PlantParams(), joints=JointRangeParams(random_zero=False)), seed=1
    )
    period = bench_config().servo.period_s
    print(
        await loop_jitter(
            "in-process plant", PlantRegisterMap(plant, lockstep_dt_s=period), seconds
        )
    )
    if not skip_daemons:
        tmp = Path("/tmp")
        for name, serial in (("sim daemon over zenoh", False), ("serial bridge on a pty", True)):
            async with sim_daemon(tmp, serial) as (url, _):
                async with open_register_map(url) as regmap:
                    print(await loop_jitter(name, regmap, seconds))
    print("\n## Fig 7.6 path (§7.5), in-process plant, lock-step\n")
    print("| tables | motion time s | goal error counts | base at most ° | dissertation s |")
    print("|---|---|---|---|---|")
    t_opt, e_opt, b_opt = await fig_7_6(adapt=False)
    print(f"| optimum | {t_opt:.2f} | {e_opt:.0f} | {b_opt:.1f} | 7.2 |")
    default_gain = bench_config().strategy.low_gain
    for gain in (default_gain, 0.7):
        t_ad, e_ad, b_ad = await fig_7_6(adapt=True, low_gain=gain)
        saving = 100 * (1 - t_ad / t_opt)
        print(
            f"| after LUT changes (low gain {gain:g}) | {t_ad:.2f} ({saving:.0f} % less) "
            f"| {e_ad:.0f} "
            f"| {b_ad:.1f} | 6.2 (15 % less) |"
        )
    for move, joint, f in adaption(FIG_7_6, PARK):
        kind = "irrelevant" if f & MoveFlags.IRRELEVANT else "irregular"
        print(f"  lut-change: move {move}, joint {joint}: {kind} stop")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="real-time run per backend")
    parser.add_argument("--skip-daemons", action="store_true", help="only the in-process backend")
    a = parser.parse_args()
    asyncio.run(main(a.seconds, a.skip_daemons))
