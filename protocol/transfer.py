"""Transfers (SOF, data chunks, EOF) and the two bodies they carry: BLOCKED units and a locus.

A transfer is applied only when it is complete and intact (§3.4: SOF immediately
followed by EOF = nothing blocked).  The receiver checks the count, the order of
the chunks (seq 0, 1, 2 … with no gap or repeat), the size and the BLAKE2b-128
digest; anything else drops the transfer with a logged reason, and the caller's
last complete state stays as it was.

Blocked body (all little-endian)::

    offset  size  field
    0       1     encoding: 1 = BITMAP_ZLIB, 2 = DELTA_ZLIB
    1       8     step_deg, float64
    9       6     grid shape (n1, n2, n3), 3 × uint16
    15      …     zlib stream of
                    BITMAP_ZLIB: one bit per node, C order over (θ1, θ2, θ3), MSB first
                                 (numpy.packbits, = cell.grid.JointGrid.pack), ceil(N/8) bytes
                    DELTA_ZLIB:  the sorted flat indices of the BLOCKED nodes, first the index,
                                 then the gaps (≥ 1), each an unsigned LEB128 varint

The sender computes both and sends the smaller: deltas win for a few obstacles,
the bitmap for a crowded grid (a 1° grid has 3.86 M nodes: 483 KB raw bitmap).
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import struct
import zlib
from dataclasses import dataclass, field
from enum import IntEnum

import msgpack
import numpy as np
import numpy.typing as npt

from cell.grid import JointGrid
from protocol.bounds import (
    BYTE,
    COMMANDED_DEG,
    ID,
    MAX_TRANSFER_BYTES,
    PATH_MAX,
    SPEED,
    Each,
    Fixed,
    Num,
    shown,
)
from protocol.codec import unpack
from protocol.errors import DecodeError, TransferError
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    SCHEMA_VERSION,
    Blocked,
    EndOfFile,
    Message,
    MoveFlags,
    Q,
    StartOfFile,
    Trajectory,
)

log = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]

DEFAULT_CHUNK_BYTES = 16 * 1024
MAX_NODES = 1 << 26
"""Largest grid a blocked body may describe (a 0.5° grid has 30.6 M nodes)."""
STEP_DEG = Num(1e-3, 180.0)
"""A grid step a blocked body may claim (then it must divide every joint range)."""
LOCUS_MOVES = Each(PATH_MAX, Fixed((*COMMANDED_DEG.items, BYTE, SPEED)))
"""A locus's rows [θ1, θ2, θ3, flags, speed]: inside the joint limits, a flag byte, (0, 1]."""
DIGEST_BYTES = 16

_HEADER = struct.Struct("<BdHHH")
_VARINT_MAX_BYTES = 4  # flat indices < MAX_NODES < 2**28


class BlockedEncoding(IntEnum):
    """First byte of a blocked body."""

    BITMAP_ZLIB = 1
    DELTA_ZLIB = 2


def digest(body: bytes) -> bytes:
    """BLAKE2b-128 of a transfer body."""
    return hashlib.blake2b(body, digest_size=DIGEST_BYTES).digest()


def _varints(values: npt.NDArray[np.int64]) -> bytes:
    """Unsigned LEB128 of each value (< 2**28), vectorised."""
    v = values.astype(np.uint32)[:, None]
    groups = (v >> (np.arange(_VARINT_MAX_BYTES, dtype=np.uint32) * 7)) & 0x7F
    nbytes = 1 + (v >= 1 << 7).astype(np.int64) + (v >= 1 << 14) + (v >= 1 << 21)
    position = np.arange(_VARINT_MAX_BYTES)
    out = groups | np.where(position < nbytes - 1, 0x80, 0).astype(np.uint32)
    return out.astype(np.uint8)[position < nbytes].tobytes()


def _unvarints(data: bytes) -> npt.NDArray[np.int64]:
    """Inverse of `_varints`; DecodeError on a truncated or over-long varint."""
    b = np.frombuffer(data, dtype=np.uint8)
    if b.size == 0:
        return np.zeros(0, dtype=np.int64)
    if b[-1] & 0x80:
        raise DecodeError("blocked body: truncated varint")
    ends = np.flatnonzero((b & 0x80) == 0)
    starts = np.concatenate(([0], ends[:-1] + 1))
    lengths = ends - starts + 1
    if lengths.max() > _VARINT_MAX_BYTES:
        raise DecodeError("blocked body: varint longer than 4 bytes")
    position = np.arange(b.size) - np.repeat(starts, lengths)
    parts = (b & 0x7F).astype(np.int64) << (7 * position)
    return np.add.reduceat(parts, starts)


def encode_blocked(step_deg: float, blocked: BoolArray) -> bytes:
    """The body of a BLOCKED transfer: whichever of bitmap or delta coding is smaller.

    Args:
        step_deg: the grid step the array was computed on.
        blocked: bool array over (θ1, θ2, θ3) nodes, True = BLOCKED.
    """
    units = np.asarray(blocked, dtype=np.bool_)
    if units.ndim != 3 or not all(0 < n <= 0xFFFF for n in units.shape):
        raise ValueError(f"blocked must be a 3-D grid array, got shape {units.shape}")
    if units.size > MAX_NODES:
        raise ValueError(f"grid of {units.size} nodes exceeds {MAX_NODES}")
    flat = units.ravel()
    bitmap = zlib.compress(np.packbits(flat).tobytes(), 6)
    indices = np.flatnonzero(flat)
    deltas = zlib.compress(_varints(np.diff(indices, prepend=0)), 6)
    encoding, stream = (
        (BlockedEncoding.DELTA_ZLIB, deltas)
        if len(deltas) < len(bitmap)
        else (BlockedEncoding.BITMAP_ZLIB, bitmap)
    )
    return _HEADER.pack(encoding, float(step_deg), *units.shape) + stream


def _inflate(stream: bytes, limit: int) -> bytes:
    """zlib-decompress at most `limit` bytes; DecodeError on a bad or oversized stream."""
    inflater = zlib.decompressobj()
    try:
        data = inflater.decompress(stream, limit)
    except zlib.error as err:
        raise DecodeError(f"blocked body: bad zlib stream: {err}") from None
    if inflater.unconsumed_tail or not inflater.eof or inflater.unused_data:
        raise DecodeError("blocked body: zlib stream truncated, larger than its grid or trailed")
    return data


def _claimed_grid(step_deg: float, shape: tuple[int, ...]) -> int:
    """The node count of the grid a body claims; DecodeError unless `step_deg` is a grid step
    (`cell.grid.JointGrid`: it divides every joint range) and `shape` is that grid's shape."""
    try:
        STEP_DEG.check(step_deg, "blocked body: grid step")
        grid = JointGrid(step_deg)
    except ValueError as err:
        raise DecodeError(str(err)) from None
    if shape != grid.shape:
        raise DecodeError(
            f"blocked body: shape {shape} is not the {step_deg:g}° grid's {grid.shape}"
        )
    if grid.size > MAX_NODES:
        raise DecodeError(f"blocked body: the {step_deg:g}° grid exceeds {MAX_NODES} nodes")
    return grid.size


def decode_blocked(body: bytes) -> tuple[float, BoolArray]:
    """Decode a BLOCKED body → (step_deg, bool array of the grid's shape).

    The body must describe exactly the joint grid it claims (the step divides the joint
    ranges, the shape is that grid's) and its stream must expand to exactly that grid:
    a bitmap of ⌈N/8⌉ bytes, or node indices inside it; no bytes may trail the stream.
    Raises DecodeError otherwise.
    """
    if len(body) < _HEADER.size:
        raise DecodeError(f"blocked body of {len(body)} bytes is shorter than its header")
    encoding, step_deg, *dims = _HEADER.unpack_from(body)
    shape = tuple(dims)
    size = _claimed_grid(step_deg, shape)
    stream = body[_HEADER.size :]
    if encoding == BlockedEncoding.BITMAP_ZLIB:
        packed = _inflate(stream, (size + 7) // 8)
        if len(packed) != (size + 7) // 8:
            raise DecodeError(f"blocked body: bitmap of {len(packed)} bytes for {size} nodes")
        spare = 8 * len(packed) - size
        if spare and packed[-1] & ((1 << spare) - 1):
            raise DecodeError("blocked body: bitmap bits set past the last node")
        bits = np.unpackbits(np.frombuffer(packed, dtype=np.uint8), count=size)
        return step_deg, bits.astype(np.bool_).reshape(shape)
    if encoding == BlockedEncoding.DELTA_ZLIB:
        gaps = _unvarints(_inflate(stream, size * _VARINT_MAX_BYTES))
        flat = np.cumsum(gaps)
        if gaps.size and ((gaps[1:] < 1).any() or flat[-1] >= size):
            raise DecodeError("blocked body: node indices not increasing or outside the grid")
        units = np.zeros(size, dtype=np.bool_)
        units[flat] = True
        return step_deg, units.reshape(shape)
    raise DecodeError(f"blocked body: unknown encoding {encoding}")


@dataclass(frozen=True, slots=True)
class LocusMove:
    """One move of a trajectory locus: the via point, its §7.3 flag byte, a speed scale 0..1."""

    q_deg: Q
    flags: MoveFlags = MoveFlags.VITAL
    speed: float = 1.0


@dataclass(frozen=True, slots=True)
class Locus:
    """A trajectory locus (planner → controller): the moves of path `path_id` for task `task_id`."""

    path_id: int
    moves: tuple[LocusMove, ...]
    task_id: int = 0


def encode_locus(locus: Locus) -> bytes:
    """The body of a TRAJECTORY transfer.

    msgpack {"v", "path_id", "task_id", "moves": [[θ1, θ2, θ3, flags, speed], …]}.
    """
    moves = [[*map(float, m.q_deg), int(m.flags), float(m.speed)] for m in locus.moves]
    if any(len(m) != 5 for m in moves):
        raise ValueError("every locus move needs three joint angles")
    wire = {
        "v": SCHEMA_VERSION,
        "path_id": int(locus.path_id),
        "task_id": int(locus.task_id),
        "moves": moves,
    }
    body: bytes = msgpack.packb(wire, use_bin_type=True)
    return body


def decode_locus(body: bytes) -> Locus:
    """Inverse of `encode_locus`; raises DecodeError naming what is wrong: besides the types,
    every move inside the joint limits with a flag byte and a speed in (0, 1], at most
    `PATH_MAX` moves, non-negative ids (the bounds of `protocol.bounds`)."""
    wire = unpack(body, "locus body")
    if not isinstance(wire, dict) or set(wire) != {"v", "path_id", "task_id", "moves"}:
        raise DecodeError("locus body must be a map of v, path_id, task_id, moves")
    if wire["v"] != SCHEMA_VERSION:
        raise DecodeError(
            f"locus schema version {shown(wire['v'])}, this end speaks {SCHEMA_VERSION}"
        )
    ids = (wire["path_id"], wire["task_id"])
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise DecodeError("locus path_id and task_id must be integers")
    rows = wire["moves"]
    if not isinstance(rows, list) or not all(
        isinstance(r, list)
        and len(r) == 5
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r)
        for r in rows
    ):
        raise DecodeError("locus moves must be [θ1, θ2, θ3, flags, speed] number rows")
    if not all(isinstance(r[3], int) for r in rows):
        raise DecodeError("locus move flags must be byte integers")
    try:
        ID.check(ids[0], "locus.path_id")
        ID.check(ids[1], "locus.task_id")
        LOCUS_MOVES.check(rows, "locus.moves")
    except ValueError as err:
        raise DecodeError(str(err)) from None
    moves = tuple(
        LocusMove((float(r[0]), float(r[1]), float(r[2])), MoveFlags(r[3]), float(r[4]))
        for r in rows
    )
    return Locus(path_id=ids[0], moves=moves, task_id=ids[1])


CHUNK_TYPES: dict[str, type[Blocked] | type[Trajectory]] = {
    CONTENT_BLOCKED: Blocked,
    CONTENT_TRAJECTORY: Trajectory,
}
"""The data-chunk message of each transfer content."""


def _chunk_type(content: str) -> type[Blocked] | type[Trajectory]:
    try:
        return CHUNK_TYPES[content]
    except KeyError:
        raise ValueError(
            f"unknown transfer content {content!r}; known: {sorted(CHUNK_TYPES)}"
        ) from None


class TransferSender:
    """Cuts bodies into transfers with fresh ids (a monotonic counter per sender)."""

    def __init__(self, first_id: int = 1) -> None:
        self._ids = itertools.count(first_id)

    def messages(
        self, content: str, body: bytes, chunk_bytes: int = DEFAULT_CHUNK_BYTES
    ) -> list[Message]:
        """SOF, the data chunks, EOF for one body (an empty body: SOF then EOF)."""
        chunk_type = _chunk_type(content)
        if chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be >= 1, got {chunk_bytes}")
        if len(body) > MAX_TRANSFER_BYTES:
            raise ValueError(f"transfer body of {len(body)} bytes exceeds {MAX_TRANSFER_BYTES}")
        transfer_id = next(self._ids)
        pieces = [body[i : i + chunk_bytes] for i in range(0, len(body), chunk_bytes)]
        out: list[Message] = [
            StartOfFile(transfer_id, content, len(pieces), len(body), digest(body))
        ]
        out += [chunk_type(transfer_id, seq, piece) for seq, piece in enumerate(pieces)]
        out.append(EndOfFile(transfer_id))
        return out


@dataclass(slots=True)
class TransferStats:
    """What a receiver did: transfers completed and dropped, stray messages ignored."""

    completed: int = 0
    dropped: int = 0
    ignored: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    last_error: TransferError | None = None


@dataclass(slots=True)
class _Pending:
    start: StartOfFile
    parts: list[bytes] = field(default_factory=list)
    received_bytes: int = 0


MAX_SENDERS = 16
"""Transfers one receiver keeps open at once (one per sender; the cell has six parties)."""


class TransferReceiver:
    """Reassembles transfers of one content, one open transfer per sender; hands over only
    intact ones.

    Each sender's transfer is tracked on its own, so a start-of-file, chunk or end-of-file
    from one sender (a forged one, or a second party sending the same content) never drops
    or completes another sender's transfer in flight.  Pass the key's sender with every
    message (`offer(env.message, env.key.sender)`); a caller that hears a single sender may
    leave it out.

    Args:
        content: "blocked" or "trajectory"; other transfers' messages are ignored.
    """

    def __init__(self, content: str) -> None:
        self.content = content
        self._chunk_type = _chunk_type(content)
        self._pending: dict[str, _Pending] = {}  # by sender, oldest first
        self.stats = TransferStats()

    @property
    def in_progress(self) -> int | None:
        """The id of the transfer being received (the latest started, if several senders'
        are open), None if none is."""
        return next(reversed(self._pending.values())).start.transfer_id if self._pending else None

    def _drop(self, sender: str, transfer_id: int, reason: str) -> None:
        error = TransferError(transfer_id, reason)
        log.warning("%s %s%s", self.content, error, f" (from {sender})" if sender else "")
        kind = reason.split(":")[0]
        self.stats.dropped += 1
        self.stats.reasons[kind] = self.stats.reasons.get(kind, 0) + 1
        self.stats.last_error = error
        pending = self._pending.get(sender)
        if pending is not None and pending.start.transfer_id == transfer_id:
            del self._pending[sender]

    def _ignore(self, msg: Message, why: str) -> None:
        log.warning("%s transfer: ignored %s: %s", self.content, type(msg).__name__, why)
        self.stats.ignored += 1
        self.stats.reasons[why] = self.stats.reasons.get(why, 0) + 1

    def offer(self, msg: Message, sender: str = "") -> bytes | None:
        """Feed one message from `sender`; returns the body when an intact transfer of that
        sender completes, else None."""
        if isinstance(msg, StartOfFile):
            self._start(sender, msg)
            return None
        if isinstance(msg, self._chunk_type):
            self._chunk(sender, msg)
            return None
        if isinstance(msg, EndOfFile):
            return self._end(sender, msg)
        self._ignore(msg, "not part of a transfer of this content")
        return None

    def _start(self, sender: str, sof: StartOfFile) -> None:
        if sof.content != self.content:
            self._ignore(sof, f"start-of-file for {shown(sof.content)}")
            return
        previous = self._pending.get(sender)
        if previous is not None:
            self._drop(
                sender,
                previous.start.transfer_id,
                f"superseded: start-of-file {sof.transfer_id} before end-of-file",
            )
        if (
            sof.chunks < 0
            or not 0 <= sof.size <= MAX_TRANSFER_BYTES
            or (sof.chunks == 0) != (sof.size == 0)
            or sof.chunks > sof.size
        ):
            self._drop(
                sender, sof.transfer_id, f"bad header: {sof.chunks} chunks, {sof.size} bytes"
            )
            return
        if len(sof.digest) != DIGEST_BYTES:
            self._drop(sender, sof.transfer_id, f"bad header: digest of {len(sof.digest)} bytes")
            return
        if len(self._pending) >= MAX_SENDERS:
            oldest, stale = next(iter(self._pending.items()))
            self._drop(oldest, stale.start.transfer_id, f"evicted: {MAX_SENDERS} senders open")
        self._pending[sender] = _Pending(sof)

    def _chunk(self, sender: str, chunk: Blocked | Trajectory) -> None:
        pending = self._pending.get(sender)
        if pending is None:
            self._ignore(chunk, "chunk without start-of-file")
            return
        if chunk.transfer_id != pending.start.transfer_id:
            self._ignore(chunk, "chunk of another transfer")
            return
        expected = len(pending.parts)
        if chunk.seq != expected:
            what = "duplicated" if chunk.seq < expected else "lost or reordered"
            self._drop(
                sender, chunk.transfer_id, f"{what}: chunk {chunk.seq} where {expected} was due"
            )
            return
        if (
            expected >= pending.start.chunks
            or pending.received_bytes + len(chunk.data) > pending.start.size
        ):
            self._drop(
                sender,
                chunk.transfer_id,
                f"oversize: more than {pending.start.chunks} chunks / {pending.start.size} bytes",
            )
            return
        pending.parts.append(chunk.data)
        pending.received_bytes += len(chunk.data)

    def _end(self, sender: str, eof: EndOfFile) -> bytes | None:
        pending = self._pending.get(sender)
        if pending is None:
            self._ignore(eof, "end-of-file without start-of-file")
            return None
        start = pending.start
        if eof.transfer_id != start.transfer_id:
            self._drop(
                sender, start.transfer_id, f"mismatched: end-of-file of transfer {eof.transfer_id}"
            )
            return None
        if len(pending.parts) != start.chunks or pending.received_bytes != start.size:
            self._drop(
                sender, start.transfer_id, f"incomplete: {len(pending.parts)}/{start.chunks} chunks"
            )
            return None
        body = b"".join(pending.parts)
        if digest(body) != start.digest:
            self._drop(sender, start.transfer_id, "corrupt: digest mismatch")
            return None
        del self._pending[sender]
        self.stats.completed += 1
        log.debug("%s transfer %d complete: %d bytes", self.content, start.transfer_id, len(body))
        return body
