"""Fuzz harness: every decoder family of the wire, mutated valid input plus random bytes.

    .venv/bin/python bench/fuzz.py [--inputs 1000000] [--family codec ...] [--seed 12]

One process, one seeded generator per family.  For each input it counts:

- **crashes**: any exception other than the family's expected refusal (`DecodeError`;
  none at all for `FrameDecoder.feed`, `TransferReceiver.offer` and the zenoh-cli decoder,
  which must never raise).  The first example of each kind is printed (hex, cut).
- **hangs**: inputs that took more than `--hang-s` (default 0.5 s) of CPU time (the
  thread's, so the other engineers' load on a shared machine does not count).  A
  watchdog (SIGALRM, wall clock) also interrupts an input that runs past 20 × that bound,
  so a real hang is counted rather than stopping the run.
- **corrupt deliveries**: something handed over that was never sent — a transfer body that
  differs from every body its sender sent, a decoded message or locus outside its bounds, a
  BLOCKED array that is not its grid's shape, a serial frame that passed its CRC though it
  was never framed (CRC-16 lets one in 65,536 damaged frames through; the payload layer then
  refuses it or it is counted here as delivered).
- for transfers also **missed**: a transfer of the clean sender, untouched, that was not
  delivered whole, in order, while other senders' traffic (mutated, forged with its ids)
  was interleaved with it.

Families: codec (`protocol.codec.decode`), framing (`FrameDecoder` → `parse_content` →
`decode`), transfer (`TransferReceiver` fed through the codec), bodies (`decode_blocked`,
`decode_locus`), g64 (G64-REQUEST/REPLY decode, requests applied to a `MemoryRegisterMap`),
zenoh-cli (`protocol.zenoh_cli_decoder.describe`).  Figures: bench/results/fuzz.md.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import struct
import sys
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cell.grid import JointGrid  # noqa: E402
from protocol.codec import check, decode, encode  # noqa: E402
from protocol.codes import Code  # noqa: E402
from protocol.errors import DecodeError, RegisterError  # noqa: E402
from protocol.g64.memory import MemoryRegisterMap  # noqa: E402
from protocol.g64.registers import DAC_ADDRESSES, READABLE  # noqa: E402
from protocol.keys import key  # noqa: E402
from protocol.messages import (  # noqa: E402
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    AllClear,
    Blocked,
    Collision,
    EndOfFile,
    EnvironmentChanged,
    Frame,
    G64Reply,
    G64Request,
    LutChange,
    Message,
    MotorCurrents,
    MoveFlags,
    NewDemand,
    RobotEntering,
    RobotLeaving,
    SimEvent,
    StartOfFile,
    State,
    Stop,
    Task,
    TaskResult,
    Trajectory,
    ViaPoint,
    WorldRequest,
)
from protocol.transfer import (  # noqa: E402
    Locus,
    LocusMove,
    TransferReceiver,
    TransferSender,
    decode_blocked,
    decode_locus,
    encode_blocked,
    encode_locus,
)
from protocol.transport.framing import (  # noqa: E402
    FrameDecoder,
    MessageFrame,
    frame,
    liveliness_content,
    message_content,
    parse_content,
)
from protocol.transport.serial import MAX_FRAME_BYTES  # noqa: E402
from protocol.zenoh_cli_decoder import describe  # noqa: E402

CELL = "rm501"
WATCHDOG_FACTOR = 20
"""An input running past this many hang bounds is interrupted (and counted as a hang)."""
SHOWN_BYTES = 48


class Hang(BaseException):
    """Raised by the watchdog inside an input that ran far past the hang bound.

    A BaseException, so the code under test (which may catch `Exception`) cannot swallow it.
    """


# ------------------------------------------------------------------ the valid corpus


def corpus_messages() -> list[Message]:
    """One or more realistic instances of every message of the catalogue."""
    q = (30.0, 20.0, 150.0)
    msgs: list[Message] = [
        StartOfFile(7, CONTENT_BLOCKED, 2, 300, bytes(range(16))),
        Blocked(7, 0, bytes(range(200))),
        Trajectory(9, 1, b"\x93\x01\x02\x03"),
        EndOfFile(7),
        EnvironmentChanged(3, "appeared", 1.7e9),
        AllClear(1.7e9 + 1.5),
        RobotEntering(q),
        RobotLeaving((100.0, 10.0, 170.0)),
        LutChange(2, MoveFlags.CHANGE_LUT | MoveFlags.IRRELEVANT, 1, 0.5, 0.1),
        Stop("peak detector: joint 1 level at t=3.100"),
        ViaPoint(4, 1, MoveFlags.VITAL, q, 1.7e9 + 2.0),
        NewDemand(4, 2, MoveFlags.NONE, (60.0, 5.0, 100.0), 1.7e9 + 2.1),
        Collision("controller", 2, q, 1.7e9 + 3.0, "joint 2: 0.10 deg/s, error 90 counts"),
        State(1.7e9, q, (60.0, 5.0, 100.0), (128, 140, 100), "following", 4, 2, 3, 1, 0),
        MotorCurrents(1.7e9, 1000.0, tuple((0.1 * i, -0.2, 0.05) for i in range(50))),
        Task(11, (150.0, 5.0, 100.0), (30.0, 5.0, 100.0), ((90.0, 40.0, 120.0),), (True, False)),
        TaskResult(11, True, "", ((30.0, 5.0, 100.0), (150.0, 5.0, 100.0)), 2.5, 3.8),
        TaskResult(12, False, "GOAL (0, 0, 200) outside the joint limits"),
        Frame(5, 1.7e9, 16, 8, "gray8", bytes(range(128))),
        SimEvent(
            1.7e9,
            "collision",
            {"obstacle": "can", "q_deg": [30.0, 20.0, 150.0], "depth_mm": 2.5, "t_sim_s": 3.1},
        ),
        SimEvent(
            1.7e9,
            "obstacle-added",
            {"name": "can", "obstacle": {"type": "cylinder", "height_mm": math.inf}},
        ),
        G64Request(1, ((0xAF404, 0x90), (0xAF406, 0x80), (0xAF504, 0x70)), (0xAF400, 0xAF401)),
        G64Reply(1, b"\x1f\x40\x05"),
        G64Reply(2, error="&AF400 is not writable"),
        WorldRequest("vision is back"),
    ]
    missing = set(Code) - {m.code for m in msgs}
    assert not missing, f"corpus lacks {sorted(c.value for c in missing)}"
    return msgs


# ------------------------------------------------------------------ mutations

_INTERESTING_BYTES = bytes(
    [0x00, 0x01, 0x7F, 0x80, 0xFF, 0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC7, 0xCB, 0xCF, 0xD3, 0xD4]
    + [0xD6, 0xD7, 0xD8, 0xDC, 0xDD, 0xDE, 0xDF, 0x90, 0x9F, 0x80, 0x8F, 0xA0, 0xBF]
)
_INTERESTING_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 1e10 + 1]
_INTERESTING_INTS = [-1, 0, 255, 256, 2**16, 2**31, 2**53 + 1, 2**63 - 1, 2**64 - 1, -(2**63)]


def _nested(depth: int, rng: np.random.Generator) -> Any:
    tree: Any = 1
    for _ in range(depth):
        tree = [tree] if rng.random() < 0.5 else {"a": tree}
    return tree


def _interesting_values() -> list[Any]:
    """Values wrong by meaning (or type) in most fields, built once: NaN, ±inf, huge and
    negative integers, long strings and bytes, deep nesting, Timestamps and ext types,
    oversized arrays, nil."""
    rng = np.random.default_rng(0)
    return [
        *_INTERESTING_FLOATS,
        *_INTERESTING_INTS,
        "",
        "x" * 65,
        "x" * 5000,
        *(_nested(d, rng) for d in (9, 100, 1000)),
        msgpack.Timestamp(1, 2),
        msgpack.Timestamp(2**33, 999_999_999),
        msgpack.ExtType(5, b""),
        msgpack.ExtType(127, b"\x00" * 8),
        [[0.0, 0.0, 0.0]] * 3,
        [[0.0, 0.0, 0.0]] * 257,
        [[0.0, 0.0, 0.0]] * 10_001,
        [0] * 65,
        bytes(17),
        bytes(65),
        bytes(70_000),
        None,
        True,
        [math.nan, 1.0, 2.0],
        {"a": math.nan},
    ]


_INTERESTING_VALUES = _interesting_values()


def _interesting_value(rng: np.random.Generator) -> Any:
    """One of `_INTERESTING_VALUES`, or a short array of random floats."""
    if rng.random() < 0.1:
        return [float(x) for x in rng.normal(0, 1e3, int(rng.integers(0, 5)))]
    return _INTERESTING_VALUES[int(rng.integers(len(_INTERESTING_VALUES)))]


def mutate_bytes(data: bytes, rng: np.random.Generator, pool: list[bytes]) -> bytes:
    """1 to 4 byte-level mutations (flip, set, insert, delete, truncate, duplicate, splice)."""
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(0, 9))
        n = len(buf)
        at = int(rng.integers(0, n + 1))
        if op == 0 and n:  # flip a bit
            i = int(rng.integers(0, n))
            buf[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and n:  # an interesting byte
            buf[int(rng.integers(0, n))] = _INTERESTING_BYTES[
                int(rng.integers(len(_INTERESTING_BYTES)))
            ]
        elif op == 2:  # insert random bytes
            buf[at:at] = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        elif op == 3 and n:  # delete a range
            buf[at : at + int(rng.integers(1, 9))] = b""
        elif op == 4 and n:  # truncate
            del buf[int(rng.integers(0, n)) :]
        elif op == 5 and n:  # duplicate a range
            end = min(n, at + int(rng.integers(1, 33)))
            buf[at:at] = buf[max(0, at - 8) : end]
        elif op == 6:  # splice with another valid input
            other = pool[int(rng.integers(len(pool)))]
            cut = int(rng.integers(0, len(other) + 1))
            buf[at:] = other[cut:]
        elif op == 7 and n >= 9:  # a float64 somewhere
            i = int(rng.integers(0, n - 8))
            value = _INTERESTING_FLOATS[int(rng.integers(len(_INTERESTING_FLOATS)))]
            buf[i : i + 9] = b"\xcb" + struct.pack(">d", value)
        elif op == 8 and n >= 9:  # a big integer somewhere
            i = int(rng.integers(0, n - 8))
            buf[i : i + 9] = (
                bytes([int(rng.choice([0xCF, 0xD3]))])
                + rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
            )
    return bytes(buf)


def mutate_wire(payload: bytes, rng: np.random.Generator) -> bytes:
    """A msgpack-level mutation: one field of a valid map gets an interesting value."""
    try:
        wire = msgpack.unpackb(payload)
    except Exception:  # already mangled by a byte-level mutation: leave it so
        return payload
    if not isinstance(wire, dict) or not wire:
        return payload
    name = list(wire)[int(rng.integers(len(wire)))]
    if rng.random() < 0.8:
        wire[name] = _interesting_value(rng)
    elif rng.random() < 0.5:
        del wire[name]
    else:
        wire[f"extra{int(rng.integers(0, 3))}"] = _interesting_value(rng)
    try:
        out: bytes = msgpack.packb(wire, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return payload
    return out


def random_bytes(rng: np.random.Generator, max_len: int = 256) -> bytes:
    return rng.integers(0, 256, int(rng.integers(0, max_len + 1)), dtype=np.uint8).tobytes()


# ------------------------------------------------------------------ bookkeeping


@dataclass(slots=True)
class Tally:
    """What one family's inputs did."""

    family: str
    inputs: int = 0
    cases: int = 0
    """Runs of the decoder; for transfers one case is a whole interleaved exchange."""
    accepted: int = 0
    refused: int = 0
    crashes: Counter[str] = field(default_factory=Counter)
    hangs: int = 0
    corrupt: int = 0
    missed: int = 0
    slowest_s: float = 0.0
    """The most CPU time one case took (not wall time: the machine is shared)."""
    slowest_case: str = ""
    slowest_wall_s: float = 0.0
    elapsed_s: float = 0.0
    examples: dict[str, str] = field(default_factory=dict)
    notes: Counter[str] = field(default_factory=Counter)

    def crash(self, err: BaseException, data: object) -> None:
        kind = f"{type(err).__name__}: {str(err)[:80]}"
        self.crashes[type(err).__name__] += 1
        if type(err).__name__ not in self.examples:
            shown = data.hex()[: 2 * SHOWN_BYTES] if isinstance(data, bytes) else repr(data)[:96]
            self.examples[type(err).__name__] = f"{kind} <- {shown}"

    @property
    def crash_count(self) -> int:
        return sum(self.crashes.values())


Run = Callable[[], int | None]
"""Runs one case and tallies it; returns how many inputs it fed (None: one)."""
Case = Callable[[np.random.Generator], tuple[object, Run]]
"""Makes one case: (what it is, for a crash report; the thunk that runs it)."""


def run_cases(
    tally: Tally,
    inputs: int,
    seed: int,
    make: Case,
    hang_s: float,
    refusals: tuple[type[BaseException], ...],
) -> Tally:
    """Run cases from `make` until `inputs` inputs were fed; the watchdog is re-armed per case.

    Logging is off meanwhile: the receivers log every refusal at WARNING, which would cost
    more than the decoding measured.
    """
    rng = np.random.default_rng(seed)
    start = time.perf_counter()

    def on_alarm(signum: int, frame: FrameType | None) -> None:
        raise Hang(f"ran past {WATCHDOG_FACTOR * hang_s:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    logging.disable(logging.CRITICAL)
    try:
        while tally.inputs < inputs:
            data, run = make(rng)
            t0, cpu0 = time.perf_counter(), time.thread_time()
            fed: int | None = None
            signal.setitimer(signal.ITIMER_REAL, WATCHDOG_FACTOR * hang_s)
            try:
                fed = run()
            except Hang:
                tally.examples.setdefault("hang", repr(data)[:96])
            except refusals:
                tally.refused += 1
            except Exception as err:  # the point: anything else is a crash
                tally.crash(err, data)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            took, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
            if cpu > hang_s:
                tally.hangs += 1
            if cpu > tally.slowest_s:
                tally.slowest_s = cpu
                tally.slowest_case = data.hex()[:96] if isinstance(data, bytes) else repr(data)[:96]
            tally.slowest_wall_s = max(tally.slowest_wall_s, took)
            tally.inputs += 1 if fed is None else fed
            tally.cases += 1
    finally:
        logging.disable(logging.NOTSET)
        signal.signal(signal.SIGALRM, previous)
    tally.elapsed_s = time.perf_counter() - start
    return tally


# ------------------------------------------------------------------ families


def _message_payloads() -> tuple[list[Message], list[bytes]]:
    msgs = corpus_messages()
    return msgs, [encode(m) for m in msgs]


def fuzz_codec(inputs: int, seed: int, hang_s: float) -> Tally:
    """decode(payload[, expected]) on mutated valid payloads, msgpack-level mutations, noise."""
    tally = Tally("codec")
    msgs, pool = _message_payloads()

    def make(rng: np.random.Generator) -> tuple[object, Run]:
        i = int(rng.integers(len(pool)))
        r = rng.random()
        if r < 0.45:
            data = mutate_bytes(pool[i], rng, pool)
        elif r < 0.9:
            data = mutate_wire(pool[i], rng)
        else:
            data = random_bytes(rng)
        expected = msgs[i].code if rng.random() < 0.5 else None

        def run() -> None:
            msg = decode(data, expected)
            tally.accepted += 1
            try:
                check(msg)
            except DecodeError:
                tally.corrupt += 1  # decoded, yet outside its bounds

        return data, run

    return run_cases(tally, inputs, seed, make, hang_s, (DecodeError,))


def fuzz_framing(inputs: int, seed: int, hang_s: float) -> Tally:
    """FrameDecoder.feed on mutated streams of frames (fed in random pieces), then
    parse_content and decode of every frame that passed its CRC."""
    tally = Tally("framing")
    msgs, payloads = _message_payloads()
    contents = [
        message_content(key(CELL, "planner", "controller", m.code), p)
        for m, p in zip(msgs, payloads, strict=True)
    ]
    contents += [liveliness_content(f"workcell/{CELL}/alive/vision", True)]
    framed = [frame(c) for c in contents]
    known = set(contents)
    decoder = FrameDecoder(MAX_FRAME_BYTES)

    def make(rng: np.random.Generator) -> tuple[object, Run]:
        stream = b"".join(framed[int(j)] for j in rng.integers(0, len(framed), 3))
        r = rng.random()
        if r < 0.8:
            stream = mutate_bytes(stream, rng, framed)
        elif r < 0.9:
            stream = random_bytes(rng, 512)
        cuts = sorted(int(c) for c in rng.integers(0, len(stream) + 1, int(rng.integers(0, 4))))

        def run() -> None:
            pieces = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
            for piece in pieces:
                for content in decoder.feed(piece):  # never raises
                    try:
                        parsed = parse_content(content)
                        if isinstance(parsed, MessageFrame):
                            decode(parsed.payload, expected=parsed.key.code)
                        tally.accepted += 1
                        if content not in known:
                            tally.corrupt += 1  # a damaged frame through CRC and decode
                    except DecodeError:
                        tally.refused += 1
                        if content not in known:
                            tally.notes["CRC passed, refused by parse/decode"] += 1
            decoder.feed(b"\x00")  # end the input's last frame so inputs stay independent

        return stream, run

    run_cases(tally, inputs, seed, make, hang_s, ())
    for reason, count in sorted(decoder.stats.reasons.items()):
        tally.notes[f"frames dropped by FrameDecoder ({reason})"] = count
        tally.refused += count
    return tally


def fuzz_transfer(inputs: int, seed: int, hang_s: float) -> Tally:
    """TransferReceiver with the planner's transfers interleaved with another sender's traffic
    (mutated bytes, forged SOF/chunk/EOF reusing the planner's ids); every message goes
    through encode → (mutation) → decode, as on the wire.  An input is one message offered
    (a case, one interleaved exchange, offers about a dozen)."""
    tally = Tally("transfer")

    def make(rng: np.random.Generator) -> tuple[object, Run]:
        content = CONTENT_TRAJECTORY if rng.random() < 0.5 else CONTENT_BLOCKED
        first = int(rng.integers(1, 1000))
        noisy = "vision" if rng.random() < 0.5 else "operator"
        sent: dict[str, list[bytes]] = {"planner": [], noisy: []}
        streams: dict[str, list[Message]] = {}
        for sender in sent:
            tx = TransferSender(first_id=first)  # both senders use the same ids: worst case
            msgs: list[Message] = []
            for _ in range(int(rng.integers(1, 3))):
                body = random_bytes(rng, 600)
                sent[sender].append(body)
                msgs += tx.messages(content, body, chunk_bytes=int(rng.integers(100, 400)))
            streams[sender] = msgs
        clean = rng.random() < 0.5  # the planner's own stream untouched
        wire: dict[str, list[bytes]] = {s: [encode(m) for m in ms] for s, ms in streams.items()}
        for sender, payloads in wire.items():
            if sender == "planner" and clean:
                continue
            for _ in range(int(rng.integers(0, 6))):
                op = rng.random()
                j = int(rng.integers(len(payloads)))
                if op < 0.4:
                    payloads[j] = mutate_bytes(payloads[j], rng, payloads)
                elif op < 0.6:
                    payloads.insert(j, payloads[int(rng.integers(len(payloads)))])
                elif op < 0.75:
                    del payloads[j]
                elif op < 0.9 and wire["planner"]:  # forge: the planner's messages as this sender
                    payloads.insert(j, wire["planner"][int(rng.integers(len(wire["planner"])))])
                else:
                    payloads.insert(j, mutate_wire(payloads[j], rng) if payloads else b"")
                if not payloads:
                    break
        order = [s for s, ps in wire.items() for _ in ps]
        rng.shuffle(order)  # interleave, keeping each sender's own order

        def run() -> int:
            rx = TransferReceiver(content)
            cursors = dict.fromkeys(wire, 0)
            delivered: dict[str, list[bytes]] = {s: [] for s in wire}
            for sender in order:
                payload = wire[sender][cursors[sender]]
                cursors[sender] += 1
                try:
                    msg = decode(payload)
                except DecodeError:
                    tally.refused += 1
                    continue
                body = rx.offer(msg, sender)  # never raises
                if body is not None:
                    tally.accepted += 1
                    delivered[sender].append(body)
                    # a forger replaying the planner's messages delivers the planner's bodies
                    if body not in sent[sender] and body not in sent["planner"]:
                        tally.corrupt += 1
            if clean and delivered["planner"] != sent["planner"]:
                tally.missed += 1
            return len(order)  # every message offered is one input

        return (content, first, clean), run

    return run_cases(tally, inputs, seed, make, hang_s, ())


def fuzz_bodies(inputs: int, seed: int, hang_s: float) -> Tally:
    """decode_blocked and decode_locus on mutated valid bodies, rebuilt headers, noise."""
    tally = Tally("bodies")
    base = np.random.default_rng(seed)
    blocked: list[bytes] = []
    for step in (5.0, 10.0):
        grid = JointGrid(step)
        for density in (0.0, 0.002, 0.05, 0.5):
            blocked.append(encode_blocked(step, base.random(grid.shape) < density))
    loci = [
        encode_locus(
            Locus(
                int(base.integers(0, 100)),
                tuple(
                    LocusMove(
                        (float(a), float(b), float(c)),
                        MoveFlags(int(base.integers(0, 4))),
                        float(base.uniform(0.1, 1)),
                    )
                    for a, b, c in zip(
                        base.uniform(-150, 150, n),
                        base.uniform(-30, 110, n),
                        base.uniform(90, 180, n),
                        strict=True,
                    )
                ),
                int(base.integers(0, 100)),
            )
        )
        for n in (0, 1, 5, 40)
    ]

    def header(rng: np.random.Generator, stream: bytes) -> bytes:
        steps = [5.0, 10.0, 7.0, 0.0, -5.0, math.nan, math.inf, 1e-300, 2.5]
        dims = [int(rng.choice([61, 29, 19, 31, 15, 10, 0, 1, 65535])) for _ in range(3)]
        step = steps[int(rng.integers(len(steps)))]
        return struct.pack("<BdHHH", int(rng.integers(0, 4)), step, *dims) + stream

    def make(rng: np.random.Generator) -> tuple[object, Run]:
        is_blocked = rng.random() < 0.5
        pool = blocked if is_blocked else loci
        body = pool[int(rng.integers(len(pool)))]
        r = rng.random()
        if r < 0.5:
            data = mutate_bytes(body, rng, pool)
        elif r < 0.7 and is_blocked:
            stream = body[15:] if rng.random() < 0.5 else zlib.compress(random_bytes(rng, 600))
            data = header(rng, stream)
        elif r < 0.85 and not is_blocked:
            data = mutate_wire(body, rng)
        else:
            data = random_bytes(rng, 600)

        def run() -> None:
            if is_blocked:
                step, units = decode_blocked(data)
                tally.accepted += 1
                if units.shape != JointGrid(step).shape:
                    tally.corrupt += 1
            else:
                locus = decode_locus(data)
                tally.accepted += 1
                flat = [x for m in locus.moves for x in (*m.q_deg, m.speed)]
                if not all(math.isfinite(x) for x in flat):
                    tally.corrupt += 1

        return data, run

    return run_cases(tally, inputs, seed, make, hang_s, (DecodeError,))


def fuzz_g64(inputs: int, seed: int, hang_s: float) -> Tally:
    """G64-REPLY and G64-REQUEST payloads (mutated), decoded with their expected code; an
    accepted request is applied to a MemoryRegisterMap, as `serve_register_map` does."""
    tally = Tally("g64")
    regmap = MemoryRegisterMap()
    base = [
        G64Request(1, tuple((a, 0x80) for a in DAC_ADDRESSES), tuple(sorted(READABLE))),
        G64Request(2, (), (0xAF400, 0xAF401, 0xAF408)),
        G64Reply(1, bytes(range(10))),
        G64Reply(2, b"", "&AF400 is not writable"),
    ]
    pool = [encode(m) for m in base]
    loop = asyncio.new_event_loop()

    def make(rng: np.random.Generator) -> tuple[object, Run]:
        i = int(rng.integers(len(pool)))
        r = rng.random()
        data = (
            mutate_bytes(pool[i], rng, pool)
            if r < 0.45
            else mutate_wire(pool[i], rng)
            if r < 0.9
            else random_bytes(rng)
        )

        def run() -> None:
            msg = decode(data, base[i].code)
            tally.accepted += 1
            if isinstance(msg, G64Reply) and len(msg.data) > 64:
                tally.corrupt += 1
            if isinstance(msg, G64Request):
                try:
                    loop.run_until_complete(regmap.exchange(dict(msg.writes), msg.reads))
                except RegisterError:
                    tally.notes["request refused by the register map"] += 1

        return data, run

    try:
        return run_cases(tally, inputs, seed, make, hang_s, (DecodeError,))
    finally:
        loop.close()


def fuzz_zenoh_cli(inputs: int, seed: int, hang_s: float) -> Tally:
    """describe(key, payload): never raises, always one line."""
    tally = Tally("zenoh-cli")
    msgs, pool = _message_payloads()
    keys = [key(CELL, "planner", "controller", m.code) for m in msgs]
    keys += ["workcell/rm501/alive/vision", "not/a/key", "", "workcell/x/y/z/w"]
    extras = [
        msgpack.packb({"v": 1, "c": "sim-event", "t": 1.0, "kind": "x", "detail": value})
        for value in (msgpack.Timestamp(1, 2), msgpack.ExtType(3, b"ab"), {"a": [[[[1]]]] * 3})
    ] + [b"\x91" * 5000, b"\x81\xa1a" * 3000 + b"\xc0"]

    def make(rng: np.random.Generator) -> tuple[object, Run]:
        i = int(rng.integers(len(pool)))
        r = rng.random()
        if r < 0.4:
            data = mutate_bytes(pool[i], rng, pool)
        elif r < 0.8:
            data = mutate_wire(pool[i], rng)
        elif r < 0.9:
            data = extras[int(rng.integers(len(extras)))]
        else:
            data = random_bytes(rng)
        k = keys[i] if rng.random() < 0.8 else keys[int(rng.integers(len(keys)))]

        def run() -> None:
            line = describe(k, data)  # never raises
            if not isinstance(line, str) or "\n" in line:
                tally.corrupt += 1
            elif line.startswith("<"):
                tally.refused += 1
            else:
                tally.accepted += 1

        return data, run

    return run_cases(tally, inputs, seed, make, hang_s, ())


FAMILIES: dict[str, Callable[[int, int, float], Tally]] = {
    "codec": fuzz_codec,
    "framing": fuzz_framing,
    "transfer": fuzz_transfer,
    "bodies": fuzz_bodies,
    "g64": fuzz_g64,
    "zenoh-cli": fuzz_zenoh_cli,
}


def report(tallies: list[Tally], hang_s: float) -> str:
    """The results table (and the first example of each crash)."""
    lines = [
        f"{'family':<10} {'inputs':>9} {'cases':>9} {'accepted':>9} {'refused':>9} {'crashes':>7}"
        f" {'hangs':>5} {'corrupt':>7} {'missed':>6} {'slowest':>9} {'wall':>8} {'time':>7}",
    ]
    for t in tallies:
        lines.append(
            f"{t.family:<10} {t.inputs:>9,} {t.cases:>9,} {t.accepted:>9,} {t.refused:>9,}"
            f" {t.crash_count:>7}"
            f" {t.hangs:>5} {t.corrupt:>7} {t.missed:>6} {t.slowest_s * 1e3:>7.1f}ms"
            f" {t.slowest_wall_s * 1e3:>6.0f}ms"
            f" {t.elapsed_s:>6.0f}s"
        )
    lines.append(
        f"(slowest: most CPU time of one case; wall: most wall time of one case;"
        f" hang bound {hang_s * 1e3:.0f} ms CPU per case)"
    )
    for t in tallies:
        lines.append(f"  {t.family} slowest case: {t.slowest_case}")
        for name, count in t.notes.items():
            lines.append(f"  {t.family}: {name}: {count:,}")
        for name, example in t.examples.items():
            lines.append(f"  {t.family} {name} ({t.crashes.get(name, t.hangs)}×): {example}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--inputs", type=int, default=1_000_000, help="inputs per family")
    parser.add_argument("--family", action="append", choices=sorted(FAMILIES), default=[])
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--hang-s", type=float, default=0.5)
    args = parser.parse_args(argv)
    tallies = []
    for name in args.family or list(FAMILIES):
        tally = FAMILIES[name](args.inputs, args.seed, args.hang_s)
        print(report([tally], args.hang_s).splitlines()[1], flush=True)
        tallies.append(tally)
    print()
    print(report(tallies, args.hang_s))
    bad = sum(t.crash_count + t.hangs + t.corrupt + t.missed for t in tallies)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
