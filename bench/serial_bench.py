"""Serial benchmark: 5° BLOCKED transfers over a noisy line, with and without ARQ; G64 cycle time.

    .venv/bin/python bench/serial_bench.py [--transfers 30] [--cycles 300]

Transfers: the 5° BLOCKED bodies of the repository's scenes (cell.cspace.blocked_units +
protocol.transfer.encode_blocked, one scene after another; then 1° bodies of three scenes,
a few kB each), vision → planner over two
`SerialTransport`s joined by `services.cellup.ptypair.PtyPair`, which models 115,200 baud
and flips each data bit with the given probability from a seeded generator.  A transfer
is *intact* if the planner's TransferReceiver hands over the very body sent, *corrupt* if
it hands over anything else (must never happen), *lost* if it hands over nothing within
the deadline.  `arq=0` is the link as it was before ARQ (plain MESSAGE frames).

G64: `G64Arm.cycle` (3 DAC writes, 7 reads) against the sim's plant
(`serve_register_map(PlantRegisterMap)`, as `sim.serial_bridge` serves it) over the same
`PtyPair` cable at 115,200 / 230,400 / 460,800 baud, with the compact G64 frames and, with
`arq=0` at both ends, the msgpack MESSAGE frames of before.  Everything runs on one event
loop, so the figures above the line time are this host's (a loaded 2-core machine).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cell.cspace import blocked_units, warm_up  # noqa: E402
from cell.grid import JointGrid  # noqa: E402
from cell.scene import load_scene  # noqa: E402
from protocol.bus import Bus  # noqa: E402
from protocol.codec import encode  # noqa: E402
from protocol.codes import Code  # noqa: E402
from protocol.errors import LinkTimeout  # noqa: E402
from protocol.g64 import G64Arm, open_register_map, serve_register_map  # noqa: E402
from protocol.g64.arm import READ_CYCLE  # noqa: E402
from protocol.g64.registers import DAC_ADDRESSES  # noqa: E402
from protocol.keys import key  # noqa: E402
from protocol.messages import CONTENT_BLOCKED, EndOfFile, G64Reply, G64Request  # noqa: E402
from protocol.transfer import TransferReceiver, encode_blocked  # noqa: E402
from protocol.transport.framing import frame, g64_content, message_content  # noqa: E402
from protocol.transport.serial import BITS_PER_BYTE, SerialTransport  # noqa: E402
from services.cellup.ptypair import PtyPair  # noqa: E402
from sim.plant import Plant  # noqa: E402
from sim.registers import PlantRegisterMap  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BAUD = 115_200
BERS = (0.0, 1e-5, 1e-4, 1e-3)
DEADLINE_ARQ_S = 30.0
DEADLINE_PLAIN_S = 1.0
"""Without ARQ a lost EOF is only noticed by waiting: 1 s is 30 × a transfer's line time."""
SERVO_PERIOD_S = 0.01
FINE_SCENES = ("two_obstacles.toml", "fig4_5_upright_cylinder.toml", "static/camera_stand.toml")
WARM_UP_CYCLES = 20
HOST_ONLY_BAUD = 100_000_000
"""A row with no line to speak of: what the two ends' software costs per cycle on this host."""


def scene_bodies() -> list[tuple[str, bytes]]:
    """(scene, 5° BLOCKED body) for every scene file of the repository."""
    grid = JointGrid(5.0)
    out = []
    for path in sorted((ROOT / "scenes").rglob("*.toml")):
        units = blocked_units(list(load_scene(path).obstacles), grid)
        out.append((str(path.relative_to(ROOT / "scenes")), encode_blocked(5.0, units)))
    return out


@dataclass
class Outcome:
    intact: int = 0
    corrupt: int = 0
    lost: int = 0
    seconds: float = 0.0
    body_bytes: int = 0
    retransmitted: int = 0
    pieces: int = 0
    flips: int = 0


async def transfers(bodies: list[bytes], ber: float, arq: bool, seed: int) -> Outcome:
    """Send each body once over a fresh noisy cable; what the planner made of them."""
    out = Outcome()
    deadline_s = DEADLINE_ARQ_S if arq else DEADLINE_PLAIN_S
    async with PtyPair("bench", line_baud=BAUD, bit_error_rate=ber, seed=seed) as cable:
        a = SerialTransport(cable.a_path, BAUD, arq=arq)
        b = SerialTransport(cable.b_path, BAUD, arq=arq)
        async with a, b:
            vision, planner = Bus(a, party="vision"), Bus(b, party="planner")
            rx = TransferReceiver(CONTENT_BLOCKED)
            codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE)
            async with planner.subscribe(*codes, maxsize=4096) as inbox:
                loop = asyncio.get_running_loop()
                for body in bodies:
                    t0 = loop.time()
                    tid = await vision.send_transfer("planner", CONTENT_BLOCKED, body)
                    verdict: bytes | None = None
                    with suppress(TimeoutError):  # its end-of-file lost: the transfer is lost
                        async with asyncio.timeout(deadline_s):
                            while True:  # what is left of a lost transfer is drained here
                                msg = (await anext(inbox)).message
                                got = rx.offer(msg)
                                if isinstance(msg, EndOfFile) and msg.transfer_id == tid:
                                    verdict = got
                                    break
                    if verdict is None:
                        out.lost += 1
                    elif verdict == body:
                        out.intact += 1
                        out.seconds += loop.time() - t0
                        out.body_bytes += len(body)
                    else:
                        out.corrupt += 1
            out.retransmitted = a.link.stats.retransmitted
            out.pieces = a.link.stats.pieces_sent
        out.flips = cable.bits_flipped
    return out


async def transfer_table(n: int, bodies: list[tuple[str, bytes]]) -> None:
    sizes = [len(b) for _, b in bodies]
    picked = [bodies[i % len(bodies)][1] for i in range(n)]
    print(
        f"5° BLOCKED transfers vision → planner at {BAUD:,} baud, {n} per row, bodies of the "
        f"{len(bodies)} scenes in scenes/ "
        f"({min(sizes)}–{max(sizes)} B, mean {np.mean(sizes):.0f} B)"
    )
    await _rows(picked)
    grid = JointGrid(1.0)
    fine = [
        encode_blocked(1.0, blocked_units(list(load_scene(ROOT / "scenes" / name).obstacles), grid))
        for name in FINE_SCENES
    ]
    print(
        f"\nthe same at 1° (a finer grid: 3.86 M nodes), {n} transfers of the bodies of "
        f"{', '.join(FINE_SCENES)} ({min(map(len, fine))}–{max(map(len, fine))} B)"
    )
    await _rows([fine[i % len(fine)] for i in range(n)])


async def _rows(bodies: list[bytes]) -> None:
    print(
        f"  {'BER':>6} {'link':>6} {'intact':>7} {'corrupt':>8} {'lost':>5} "
        f"{'ms/transfer':>12} {'goodput B/s':>12} {'vs clean':>9} {'repeats':>8} {'flips':>6}"
    )
    clean: dict[bool, float] = {}
    for ber in BERS:
        for arq in (False, True):
            o = await transfers(bodies, ber, arq, seed=int(ber * 1e7) + 1)
            rate = o.body_bytes / o.seconds if o.seconds else 0.0
            if ber == 0.0:
                clean[arq] = rate
            ms = 1e3 * o.seconds / o.intact if o.intact else float("nan")
            print(
                f"  {ber:>6.0e} {'arq' if arq else 'plain':>6} {o.intact:>4}/{len(bodies):<2} "
                f"{o.corrupt:>8} {o.lost:>5} {ms:>12.1f} {rate:>12.0f} "
                f"{rate / clean[arq] if clean.get(arq) else 0:>9.2f} "
                f"{o.retransmitted:>8} {o.flips:>6}"
            )


async def g64_cycle_times(baud: int, arq: bool, cycles: int) -> tuple[list[float], int]:
    """Per-cycle seconds of `G64Arm.cycle` against the sim's plant served over a cable
    that models `baud`; and how many cycles were missed (dropped past the deadline, lost)."""
    samples: list[float] = []
    missed = 0
    async with PtyPair("g64", line_baud=None if baud == HOST_ONLY_BAUD else baud) as cable:
        server = SerialTransport(cable.b_path, baud, arq=arq)
        async with server, asyncio.TaskGroup() as tg:
            serving = tg.create_task(
                serve_register_map(Bus(server, party="sim"), PlantRegisterMap(Plant())),
                name="bench.g64-server",
            )
            url = f"serial://{cable.a_path}?baud={baud}&arq={int(arq)}"
            async with open_register_map(url, timeout_s=0.25, retries=0) as regmap:
                arm = G64Arm(regmap)
                for i in range(cycles + WARM_UP_CYCLES):
                    t0 = time.perf_counter()
                    try:
                        await arm.cycle((0x80, 0x80, 0x80))
                    except LinkTimeout:  # dropped past its deadline, or lost: a missed cycle
                        missed += i >= WARM_UP_CYCLES
                        continue
                    if i >= WARM_UP_CYCLES:
                        samples.append(time.perf_counter() - t0)
            serving.cancel()
    return samples, missed


async def g64_cycles(cycles: int) -> None:
    request = G64Request(1, tuple((a, 0x80) for a in DAC_ADDRESSES), READ_CYCLE)
    reply = G64Reply(1, data=bytes(len(READ_CYCLE)))
    req_key = key("rm501", "controller", "sim", Code.G64_REQUEST)
    rep_key = key("rm501", "sim", "controller", Code.G64_REPLY)
    wire = {
        False: len(frame(message_content(req_key, encode(request))))
        + len(frame(message_content(rep_key, encode(reply)))),
        True: len(frame(g64_content(req_key, encode(request)) or b""))
        + len(frame(g64_content(rep_key, encode(reply)) or b"")),
    }
    print(
        f"\nG64 servo cycle (3 DAC writes, 7 reads: G64Arm.cycle) against the sim's plant, "
        f"served over a cable that models the line rate; {cycles} cycles per row; "
        f"servo period {SERVO_PERIOD_S * 1e3:.0f} ms"
    )
    print(
        f"  {'baud':>9} {'frames':>18} {'wire':>6} {'line':>8} "
        f"{'p50':>8} {'p90':>8} {'p99':>8} {'> 10 ms':>8} {'missed':>7}"
    )
    for baud in (115_200, 230_400, 460_800, HOST_ONLY_BAUD):
        for arq in (False, True):
            samples, missed = await g64_cycle_times(baud, arq, cycles)
            ms = np.asarray(samples) * 1e3
            line_ms = wire[arq] * BITS_PER_BYTE / baud * 1e3
            what = "compact G64" if arq else "msgpack (arq=0)"
            rate = "host only" if baud == HOST_ONLY_BAUD else f"{baud:,}"
            print(
                f"  {rate:>9} {what:>18} {wire[arq]:>4} B {line_ms:>5.1f} ms "
                f"{np.percentile(ms, 50):>5.1f} ms {np.percentile(ms, 90):>5.1f} ms "
                f"{np.percentile(ms, 99):>5.1f} ms "
                f"{int((ms > SERVO_PERIOD_S * 1e3).sum()):>8} {missed:>7}"
            )


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transfers", type=int, default=30, help="transfers per row (≥ 30)")
    parser.add_argument("--cycles", type=int, default=300, help="G64 cycles per line rate")
    args = parser.parse_args()
    warm_up()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    await transfer_table(args.transfers, scene_bodies())
    await g64_cycles(args.cycles)


if __name__ == "__main__":
    asyncio.run(main())
