"""Protocol benchmark: zenoh latency via an embedded router, serial framing, blocked transfer time.

    .venv/bin/python bench/protocol_bench.py [--messages 2000]

Prints our figures next to the reference ones (docs/ARCHITECTURE.md §7 for zenoh; the 1990 RS-232
link for the transfer).  A pty does not throttle to the baud rate, so line time is
modelled: 8N1 framing = 10 bits on the wire per byte.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cell.cspace import blocked_units  # noqa: E402
from cell.grid import JointGrid  # noqa: E402
from cell.obstacles import Cylinder  # noqa: E402
from protocol.bus import Bus  # noqa: E402
from protocol.codec import encode  # noqa: E402
from protocol.codes import Code  # noqa: E402
from protocol.messages import (  # noqa: E402
    CONTENT_BLOCKED,
    Blocked,
    Frame,
    Message,
    MotorCurrents,
    State,
    Stop,
)
from protocol.transfer import TransferReceiver, TransferSender, encode_blocked  # noqa: E402
from protocol.transport.framing import frame, message_content  # noqa: E402
from protocol.transport.serial import SerialTransport  # noqa: E402
from protocol.transport.zenoh import ZenohTransport  # noqa: E402

BAUD = 115_200
BITS_PER_BYTE = 10  # start + 8 data + stop
SERIAL_CHUNK_BYTES = 1024


def line_time_s(n_bytes: int, baud: int = BAUD) -> float:
    """Seconds to clock `n_bytes` through an 8N1 line at `baud`."""
    return n_bytes * BITS_PER_BYTE / baud


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def percentiles_ms(samples_ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


async def zenoh_latency(n: int) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    state = State(
        t=0.0,
        q_deg=(10.0, 20.0, 150.0),
        target_deg=(0.0, 0.0, 180.0),
        dacs=(128, 128, 128),
        mode="following",
        path_id=1,
        move=3,
    )
    async with (
        ZenohTransport("router", listen=[endpoint]),
        ZenohTransport("client", connect=[endpoint]) as a,
        ZenohTransport("client", connect=[endpoint]) as b,
    ):
        controller, planner = Bus(a, party="controller"), Bus(b, party="planner")
        async with planner.subscribe(Code.STATE, maxsize=4096) as inbox:
            await controller.wait_matched("planner", Code.STATE, 5.0)
            samples: list[int] = []
            for _ in range(n + 100):
                t0 = time.perf_counter_ns()
                await controller.send("planner", state)
                await anext(inbox)
                samples.append(time.perf_counter_ns() - t0)
            p50, p99, worst = percentiles_ms(samples[100:])  # first 100: warm-up
            print(
                f"zenoh put→receive (Bus, {len(encode(state))} B State, "
                f"client→router→client, one process, n={n})"
            )
            print(f"  ours:      p50 {p50:.3f} ms   p99 {p99:.3f} ms   max {worst:.3f} ms")
            print(
                "  reference: p50 ≈ 0.25 ms  p99 ≈ 1 ms "
                "(docs/ARCHITECTURE.md §7, raw zenoh-python, three processes)"
            )

        payload = os.urandom(32)
        count = 20_000
        async with b.subscribe(
            "workcell/rm501/controller/planner/motor-currents", maxsize=count + 10
        ) as raw:
            await controller.wait_matched("planner", Code.MOTOR_CURRENTS, 5.0)
            t0 = time.perf_counter()
            for _ in range(count):
                await a.publish("workcell/rm501/controller/planner/motor-currents", payload)
            got = 0
            try:
                async with asyncio.timeout(10):
                    async for _ in raw:
                        got += 1
                        if got == count:
                            break
            except TimeoutError:
                pass
            dt = time.perf_counter() - t0
            print(
                f"  throughput: {got}/{count} 32-byte puts received in {dt:.2f} s = "
                f"{got / dt / 1e3:.0f} k msg/s "
                f"(reference ≈ 500 k msg/s raw zenoh)"
            )


def framing_overhead() -> None:
    rng = np.random.default_rng(42)
    samples: list[tuple[str, Message]] = [
        ("STOP", Stop("collision")),
        (
            "STATE",
            State(1.0, (10.0, 20.0, 150.0), (0.0, 0.0, 180.0), (128, 130, 120), "following", 7, 3),
        ),
        (
            "MOTOR-CURRENTS ×50",
            MotorCurrents(
                0.0, 500.0, tuple(tuple(map(float, r)) for r in rng.normal(0, 1, (50, 3)))
            ),
        ),
        (
            "BLOCKED chunk 1 KiB",
            Blocked(1, 0, rng.integers(0, 256, 1024, dtype=np.uint8).tobytes()),
        ),
        (
            "FRAME 256×160 gray8",
            Frame(
                1, 0.0, 256, 160, "gray8", rng.integers(0, 256, 256 * 160, dtype=np.uint8).tobytes()
            ),
        ),
    ]
    print("\nserial framing overhead (wire bytes ÷ bytes of the data itself)")
    print(
        f"  {'message':<22}{'data B':>8}{'msgpack B':>11}{'wire B':>9}"
        f"{'wire/msgpack':>14}{'wire/data':>11}"
    )
    for name, msg in samples:
        payload = encode(msg)
        data = getattr(msg, "data", payload)
        key = f"workcell/rm501/planner/controller/{msg.code.value}"
        wire = frame(message_content(key, payload))
        data_len = len(data) if isinstance(data, bytes) else len(payload)
        print(
            f"  {name:<22}{data_len:>8}{len(payload):>11}{len(wire):>9}"
            f"{len(wire) / len(payload):>14.3f}"
            f"{len(wire) / data_len:>11.3f}"
        )


def cylinder_units() -> tuple[npt.NDArray[np.bool_], str]:
    grid = JointGrid(5.0)
    obstacle = Cylinder((250.0, 100.0), 80.0, 200.0)
    return blocked_units([obstacle], grid), "cylinder Ø80×200 mm at (250, 100) mm"


def random_units(n: int) -> tuple[npt.NDArray[np.bool_], str]:
    grid = JointGrid(5.0)
    units = grid.empty().ravel()
    units[np.random.default_rng(42).choice(units.size, n, replace=False)] = True
    return units.reshape(grid.shape), f"{n} nodes scattered at random (worst case)"


async def transfer_over_pty(body: bytes) -> float:
    """Wall time to move one transfer between two SerialTransports on a pty cable (CPU cost)."""
    import pty
    import select
    import threading
    import tty

    fds = [pty.openpty(), pty.openpty()]
    for _, slave in fds:
        tty.setraw(slave)
    stop = threading.Event()

    def relay() -> None:
        peer = {fds[0][0]: fds[1][0], fds[1][0]: fds[0][0]}
        while not stop.is_set():
            for fd in select.select(list(peer), [], [], 0.05)[0]:
                os.write(peer[fd], os.read(fd, 65536))

    thread = threading.Thread(target=relay, daemon=True)
    thread.start()
    try:
        async with (
            SerialTransport(os.ttyname(fds[0][1])) as a,
            SerialTransport(os.ttyname(fds[1][1])) as b,
        ):
            rx = TransferReceiver(CONTENT_BLOCKED)
            codes = (Code.START_OF_FILE, Code.BLOCKED, Code.END_OF_FILE)
            async with Bus(b, party="planner").subscribe(*codes, maxsize=4096) as inbox:
                t0 = time.perf_counter()
                await Bus(a, party="vision").send_transfer("planner", CONTENT_BLOCKED, body)
                result = None
                while result is None:
                    result = rx.offer((await anext(inbox)).message)
                return time.perf_counter() - t0
    finally:
        stop.set()
        thread.join()
        for pair in fds:
            for fd in pair:
                os.close(fd)


async def blocked_transfer() -> None:
    print(f"\n5° BLOCKED transfer at {BAUD:,} baud 8N1 (serial chunks of {SERIAL_CHUNK_BYTES} B)")
    for units, what in (cylinder_units(), random_units(2500)):
        nodes = int(units.sum())
        body = encode_blocked(5.0, units)
        msgs = TransferSender().messages(CONTENT_BLOCKED, body, SERIAL_CHUNK_BYTES)
        wire = sum(
            len(frame(message_content(f"workcell/rm501/vision/planner/{m.code.value}", encode(m))))
            for m in msgs
        )
        explicit = nodes * 3  # the 1990 form: one byte per joint index per node, nothing else
        pty_s = await transfer_over_pty(body)
        print(f"  {what}: {nodes} BLOCKED nodes")
        print(
            f"    body {len(body)} B ({'bitmap' if body[0] == 1 else 'delta'}+zlib), "
            f"{len(msgs)} messages, "
            f"{wire} B on the wire"
        )
        print(f"    ours at line rate:           {line_time_s(wire) * 1e3:8.1f} ms")
        print(
            f"    line-rate minimum (body):    {line_time_s(len(body)) * 1e3:8.1f} ms   "
            f"(framing+messages ×{wire / len(body):.2f})"
        )
        print(
            f"    1990-style list, 3 B/node:   {line_time_s(explicit) * 1e3:8.1f} ms   "
            f"({explicit} B)"
        )
        print(
            f"    measured over a pty:         {pty_s * 1e3:8.1f} ms   "
            "(unthrottled: CPU cost of framing/decoding)"
        )


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=2000, help="latency samples")
    args = parser.parse_args()
    await zenoh_latency(args.messages)
    framing_overhead()
    await blocked_transfer()


if __name__ == "__main__":
    asyncio.run(main())
