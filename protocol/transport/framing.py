"""Serial framing: COBS byte stuffing, CRC-16, and the frame layout (PROTOCOL.md §5).

On the wire every frame is ``00 | COBS(content | CRC) | 00``: COBS removes every
zero byte from the frame, so a zero always means "frame boundary" and a receiver
that joins mid-stream or meets line noise resynchronises at the next zero.  The
CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, `binascii.crc_hqx`), big-endian,
over the content.  Content layouts (all numbers are single bytes)::

    MESSAGE     01 | sender | recipient | code | cell length n | cell (n ASCII) | payload (msgpack)
    LIVELINESS  02 | party  | state (1 alive, 0 gone) | cell length n | cell

Party numbers are 1 + the index in `protocol.codes.PARTIES`; code numbers are `Code.number`.
"""

from __future__ import annotations

import binascii
import logging
from dataclasses import dataclass, field

from protocol.codes import CODES_BY_NUMBER, PARTIES
from protocol.errors import DecodeError, FramingError
from protocol.keys import Key, alive, key, parse, parse_alive
from protocol.transport.base import TransportStats

log = logging.getLogger(__name__)

MESSAGE = 0x01
LIVELINESS = 0x02
CRC_BYTES = 2
MAX_CELL_BYTES = 63
PARTY_NUMBERS: dict[str, int] = {p: i + 1 for i, p in enumerate(PARTIES)}
PARTIES_BY_NUMBER: dict[int, str] = {n: p for p, n in PARTY_NUMBERS.items()}


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of `data`."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the same bytes with no zero in them (+1 byte per 254)."""
    out = bytearray()
    blocks = data.split(b"\x00")
    for i, block in enumerate(blocks):
        last = i == len(blocks) - 1
        while len(block) >= 254:
            out += b"\xff" + block[:254]
            block = block[254:]
            if not block and last:
                return bytes(out)
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of `cobs_encode`; FramingError if the stuffing is inconsistent."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FramingError("zero byte inside a COBS frame")
        end = i + code
        if end > n:
            raise FramingError(
                f"COBS block of {code - 1} bytes runs past the end of a {n}-byte frame"
            )
        out += data[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def frame(content: bytes) -> bytes:
    """Wire bytes for one frame: delimiter, COBS(content + CRC), delimiter."""
    return b"\x00" + cobs_encode(content + crc16(content).to_bytes(CRC_BYTES, "big")) + b"\x00"


def _cell_bytes(cell: str) -> bytes:
    raw = cell.encode("ascii")
    if not 1 <= len(raw) <= MAX_CELL_BYTES:
        raise ValueError(f"cell name {cell!r} must be 1..{MAX_CELL_BYTES} ASCII bytes")
    return bytes([len(raw)]) + raw


def message_content(keyexpr: str, payload: bytes) -> bytes:
    """MESSAGE content for a concrete workcell key; ValueError for any other key."""
    try:
        k = parse(keyexpr)
    except DecodeError as err:
        raise ValueError(f"a serial line carries workcell message keys only: {err}") from None
    header = bytes([MESSAGE, PARTY_NUMBERS[k.sender], PARTY_NUMBERS[k.recipient], k.code.number])
    return header + _cell_bytes(k.cell) + payload


def liveliness_content(keyexpr: str, is_alive: bool) -> bytes:
    """LIVELINESS content for a token key `workcell/<cell>/alive/<party>`."""
    try:
        cell, party = parse_alive(keyexpr)
    except DecodeError as err:
        raise ValueError(str(err)) from None
    return bytes([LIVELINESS, PARTY_NUMBERS[party], int(is_alive)]) + _cell_bytes(cell)


@dataclass(frozen=True, slots=True)
class MessageFrame:
    """A decoded MESSAGE frame."""

    key: Key
    payload: bytes


@dataclass(frozen=True, slots=True)
class LivelinessFrame:
    """A decoded LIVELINESS frame (a heartbeat, or a goodbye)."""

    key: str
    alive: bool


def _party(number: int) -> str:
    try:
        return PARTIES_BY_NUMBER[number]
    except KeyError:
        raise DecodeError(f"unknown party number {number}") from None


def _cell(content: bytes, at: int) -> tuple[str, int]:
    if at >= len(content):
        raise DecodeError("frame ends before its cell name")
    n = content[at]
    raw = content[at + 1 : at + 1 + n]
    if not 1 <= n <= MAX_CELL_BYTES or len(raw) != n:
        raise DecodeError(f"bad cell name length {n}")
    try:
        cell = raw.decode("ascii")
        key(cell, "*", "*", "*")  # same rule as every key chunk
    except (UnicodeDecodeError, ValueError):
        raise DecodeError(f"bad cell name {raw!r}") from None
    return cell, at + 1 + n


def parse_content(content: bytes) -> MessageFrame | LivelinessFrame:
    """A CRC-checked frame's content → its meaning; DecodeError for a bad layout."""
    if len(content) < 4:
        raise DecodeError(f"frame of {len(content)} bytes is too short")
    kind = content[0]
    if kind == MESSAGE:
        sender, recipient = _party(content[1]), _party(content[2])
        try:
            code = CODES_BY_NUMBER[content[3]]
        except KeyError:
            raise DecodeError(f"unknown code number {content[3]}") from None
        cell, at = _cell(content, 4)
        return MessageFrame(Key(cell, sender, recipient, code), content[at:])
    if kind == LIVELINESS:
        party = _party(content[1])
        if content[2] not in (0, 1):
            raise DecodeError(f"bad liveliness state {content[2]}")
        cell, at = _cell(content, 3)
        if at != len(content):
            raise DecodeError("trailing bytes after a liveliness frame")
        return LivelinessFrame(alive(cell, party), bool(content[2]))
    raise DecodeError(f"unknown frame type {kind:#04x}")


@dataclass(slots=True)
class FramingStats:
    """What the decoder saw: good frames and each kind of damage."""

    frames: int = 0
    bytes_in: int = 0
    bad_cobs: int = 0
    bad_crc: int = 0
    oversize: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


class FrameDecoder:
    """Bytes from the line → CRC-checked frame contents; never raises, resynchronises on every zero.

    Args:
        max_frame_bytes: longest frame accepted (COBS-encoded); longer runs are discarded
            up to the next delimiter.
        rejects: the owning transport's counters, charged one `reject` per damaged frame.
    """

    def __init__(self, max_frame_bytes: int, rejects: TransportStats | None = None) -> None:
        self.max_frame_bytes = max_frame_bytes
        self.stats = FramingStats()
        self._rejects = rejects
        self._buffer = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes]:
        """Feed received bytes; returns the contents of the frames they completed."""
        self.stats.bytes_in += len(data)
        self._buffer += data
        *segments, rest = self._buffer.split(b"\x00")
        self._buffer = bytearray(rest)
        out: list[bytes] = []
        for segment in segments:
            if self._discarding:  # the tail of an oversize frame
                self._discarding = False
                continue
            if segment:
                content = self._check(bytes(segment))
                if content is not None:
                    out.append(content)
        if len(self._buffer) > self.max_frame_bytes:
            self._count("oversize")
            self.stats.oversize += 1
            self._buffer.clear()
            self._discarding = True
        return out

    def _count(self, reason: str) -> None:
        self.stats.reasons[reason] = self.stats.reasons.get(reason, 0) + 1
        if self._rejects is not None:
            self._rejects.reject(f"frame-{reason}")
        log.debug("serial frame dropped: %s", reason)

    def _check(self, segment: bytes) -> bytes | None:
        if len(segment) > self.max_frame_bytes:
            self.stats.oversize += 1
            self._count("oversize")
            return None
        try:
            raw = cobs_decode(segment)
        except FramingError:
            self.stats.bad_cobs += 1
            self._count("cobs")
            return None
        if len(raw) <= CRC_BYTES or crc16(raw[:-CRC_BYTES]) != int.from_bytes(
            raw[-CRC_BYTES:], "big"
        ):
            self.stats.bad_crc += 1
            self._count("crc")
            return None
        self.stats.frames += 1
        return raw[:-CRC_BYTES]
