"""Serial framing: COBS byte stuffing, CRC-16, and the frame layout (PROTOCOL.md §5).

On the wire every frame is ``00 | COBS(content | CRC) | 00``: COBS removes every
zero byte from the frame, so a zero always means "frame boundary" and a receiver
that joins mid-stream or meets line noise resynchronises at the next zero.  The
CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, `binascii.crc_hqx`), big-endian,
over the content.  Content layouts (single bytes unless a width is given; numbers big-endian)::

    MESSAGE     01 | sender | recipient | code | cell length n | cell (n ASCII) | payload (msgpack)
    LIVELINESS  02 | party  | state (1 alive, 0 gone) | cell length n | cell
    G64-REQUEST 03 | sender | recipient | cell length n | cell | req_id u32 | write count w |
                   w × (address u24, byte) | read count r | r × address u24
    G64-REPLY   04 | sender | recipient | cell length n | cell | req_id u32 |
                   status (0 data, 1 error) | length m | the m bytes read, or the error text (UTF-8)
    DATA        05 | channel | seq u16 | flags (bit 0: last piece) | length m |
                   m bytes of a MESSAGE content
    ACK         06 | channel | next seq due u16 | received-after-next bitmap u32
    SYNC        07 | epoch u32
    SYNC-ACK    08 | epoch u32

Types 01-04 are messages; 05-08 are the link layer of `protocol.transport.arq` (sequence
numbers, acknowledgements, resynchronisation), which carries a MESSAGE content reliably in
DATA pieces.  G64-REQUEST and G64-REPLY are the compact form of the g64-request and
g64-reply messages (a servo cycle in 53 + 26 bytes on the wire instead of 177): the
receiver turns them back into the msgpack payload, so above the framing they are ordinary
messages.

Every layout is checked for its exact length: a bit error that turns a frame's closing
delimiter 00 into 01 makes the receiver decode one more byte (COBS: an empty block after an
implied zero), and because this CRC leaves no remainder after its own check bytes, the
longer frame passes it (content ‖ CRC high byte, then CRC low byte ‖ 00).  A MESSAGE's
msgpack payload refuses the extra byte; every other type carries its length.

Party numbers are 1 + the index in `protocol.codes.PARTIES`; code numbers are `Code.number`.
"""

from __future__ import annotations

import binascii
import logging
from dataclasses import dataclass, field

from protocol.codec import decode, encode
from protocol.codes import CODES_BY_NUMBER, PARTIES, Code
from protocol.errors import DecodeError, FramingError
from protocol.keys import Key, alive, key, parse, parse_alive
from protocol.messages import G64Reply, G64Request
from protocol.transport.base import TransportStats

log = logging.getLogger(__name__)

MESSAGE = 0x01
LIVELINESS = 0x02
G64_REQUEST = 0x03
G64_REPLY = 0x04
DATA = 0x05
ACK = 0x06
SYNC = 0x07
SYNC_ACK = 0x08
MESSAGE_TYPES = frozenset({MESSAGE, G64_REQUEST, G64_REPLY})
"""Contents that carry one message (what a DATA piece stream reassembles to)."""
LAST_PIECE = 0x01
"""DATA flag: this piece ends its content."""
G64_ADDRESS_LIMIT = 1 << 24
"""Addresses the compact G64 frames can carry (3 bytes; the rack's are 0xAF4xx/0xAF5xx)."""
G64_MAX_ITEMS = 255
MAX_PIECE_BYTES = 255
REPLY_DATA, REPLY_ERROR = 0, 1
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


def g64_content(keyexpr: str, payload: bytes) -> bytes | None:
    """The compact G64-REQUEST / G64-REPLY content of a g64 message, or None.

    None when the key is not a g64 code, the payload does not decode (it then goes as
    a MESSAGE, and the far end rejects it as it would have), or a number does not fit
    the compact layout (an address of 2**24 or more, more than 255 writes or reads, a
    req_id of 2**32 or more): such a message goes as a MESSAGE frame, as before.
    """
    try:
        k = parse(keyexpr)
    except DecodeError:
        return None
    if k.code not in (Code.G64_REQUEST, Code.G64_REPLY):
        return None
    try:
        msg = decode(payload, expected=k.code)
    except DecodeError:
        return None
    head = bytes([PARTY_NUMBERS[k.sender], PARTY_NUMBERS[k.recipient]]) + _cell_bytes(k.cell)
    if isinstance(msg, G64Request):
        return _compact_request(head, msg)
    assert isinstance(msg, G64Reply)
    status, text = (REPLY_ERROR, msg.error.encode()) if msg.error else (REPLY_DATA, msg.data)
    if not 0 <= msg.req_id < 1 << 32 or len(text) > G64_MAX_ITEMS:
        return None
    return (
        bytes([G64_REPLY])
        + head
        + msg.req_id.to_bytes(4, "big")
        + bytes([status, len(text)])
        + text
    )


def _compact_request(head: bytes, msg: G64Request) -> bytes | None:
    writes, reads = msg.writes, msg.reads
    if (
        not 0 <= msg.req_id < 1 << 32
        or len(writes) > G64_MAX_ITEMS
        or len(reads) > G64_MAX_ITEMS
        or not all(0 <= a < G64_ADDRESS_LIMIT and 0 <= v <= 0xFF for a, v in writes)
        or not all(0 <= a < G64_ADDRESS_LIMIT for a in reads)
    ):
        return None
    body = bytearray([G64_REQUEST]) + head + msg.req_id.to_bytes(4, "big")
    body.append(len(writes))
    for address, value in writes:
        body += address.to_bytes(3, "big") + bytes([value])
    body.append(len(reads))
    for address in reads:
        body += address.to_bytes(3, "big")
    return bytes(body)


def data_content(channel: int, seq: int, last: bool, piece: bytes) -> bytes:
    """DATA content: one piece of a MESSAGE content on a reliable channel."""
    if len(piece) > MAX_PIECE_BYTES:
        raise ValueError(f"a DATA piece carries at most {MAX_PIECE_BYTES} bytes")
    return bytes([DATA, channel]) + seq.to_bytes(2, "big") + bytes([int(last), len(piece)]) + piece


def ack_content(channel: int, next_seq: int, received: int) -> bytes:
    """ACK content: every seq before `next_seq` received, and bit i of `received` = next+1+i."""
    return bytes([ACK, channel]) + next_seq.to_bytes(2, "big") + received.to_bytes(4, "big")


def sync_content(epoch: int, *, ack: bool = False) -> bytes:
    """SYNC (an end announcing its epoch) or SYNC-ACK (echoing the far end's)."""
    return bytes([SYNC_ACK if ack else SYNC]) + epoch.to_bytes(4, "big")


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


@dataclass(frozen=True, slots=True)
class DataFrame:
    """A decoded DATA frame: piece `seq` of a content on reliable `channel`."""

    channel: int
    seq: int
    last: bool
    piece: bytes


@dataclass(frozen=True, slots=True)
class AckFrame:
    """A decoded ACK frame."""

    channel: int
    next_seq: int
    received: int


@dataclass(frozen=True, slots=True)
class SyncFrame:
    """A decoded SYNC (`ack` False) or SYNC-ACK frame."""

    epoch: int
    ack: bool


Frame = MessageFrame | LivelinessFrame | DataFrame | AckFrame | SyncFrame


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


def _g64_message(kind: int, content: bytes) -> MessageFrame:
    """A compact G64 content → the g64 message it stands for, as a msgpack MESSAGE."""
    sender, recipient = _party(content[1]), _party(content[2])
    cell, at = _cell(content, 3)
    if len(content) < at + 5:
        raise DecodeError("G64 frame ends before its req_id")
    req_id = int.from_bytes(content[at : at + 4], "big")
    at += 4
    if kind == G64_REPLY:
        if len(content) < at + 2 or len(content) != at + 2 + content[at + 1]:
            raise DecodeError("G64 reply length does not match its count")
        status, rest = content[at], content[at + 2 :]
        if status == REPLY_DATA:
            reply = G64Reply(req_id, data=rest)
        elif status == REPLY_ERROR:
            try:
                reply = G64Reply(req_id, error=rest.decode())
            except UnicodeDecodeError:
                raise DecodeError("G64 reply error text is not UTF-8") from None
        else:
            raise DecodeError(f"bad G64 reply status {status}")
        return MessageFrame(Key(cell, sender, recipient, Code.G64_REPLY), encode(reply))
    n_writes = content[at]
    writes_end = at + 1 + 4 * n_writes
    if len(content) < writes_end + 1:
        raise DecodeError("G64 request ends inside its writes")
    writes = tuple(
        (int.from_bytes(content[i : i + 3], "big"), content[i + 3])
        for i in range(at + 1, writes_end, 4)
    )
    n_reads = content[writes_end]
    if len(content) != writes_end + 1 + 3 * n_reads:
        raise DecodeError("G64 request length does not match its read count")
    reads = tuple(
        int.from_bytes(content[i : i + 3], "big") for i in range(writes_end + 1, len(content), 3)
    )
    request = G64Request(req_id, writes, reads)
    return MessageFrame(Key(cell, sender, recipient, Code.G64_REQUEST), encode(request))


def _fixed(content: bytes, n: int, what: str) -> None:
    if len(content) != n:
        raise DecodeError(f"{what} frame of {len(content)} bytes, expected {n}")


def parse_content(content: bytes) -> Frame:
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
    if kind in (G64_REQUEST, G64_REPLY):
        return _g64_message(kind, content)
    if kind == DATA:
        if len(content) < 7 or content[4] & ~LAST_PIECE or len(content) != 6 + content[5]:
            raise DecodeError("bad DATA frame (flags or length)")
        seq = int.from_bytes(content[2:4], "big")
        return DataFrame(content[1], seq, bool(content[4] & LAST_PIECE), content[6:])
    if kind == ACK:
        _fixed(content, 8, "ACK")
        next_seq = int.from_bytes(content[2:4], "big")
        return AckFrame(content[1], next_seq, int.from_bytes(content[4:8], "big"))
    if kind in (SYNC, SYNC_ACK):
        _fixed(content, 5, "SYNC")
        return SyncFrame(int.from_bytes(content[1:5], "big"), kind == SYNC_ACK)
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
