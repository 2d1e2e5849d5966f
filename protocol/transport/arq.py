"""Selective-repeat ARQ for a serial line: numbered pieces, ACKs with a bitmap, resynchronisation.

Why selective repeat with small pieces, not per-frame stop-and-wait or per-transfer NAKs:

- A line at 115,200 baud with bit error rate 10⁻³ loses half of all 64-byte frames and
  every 1 KiB frame (P(intact) = (1 − p)^bits: e^−0.6 and e^−8.6).  So a message is cut
  into pieces of `DEFAULT_PIECE_BYTES`.  64 bytes (11 of framing each) give a goodput of
  47 % at 10⁻³ (32: 53 %, 128: 30 %) and 85 % on a clean line (32: 74 %, 128: 92 %), and a
  bulk piece ahead of a G64 cycle holds the line for ≤ 6.5 ms.
- Stop-and-wait would idle the line for a round trip (a few ms of host latency) after each
  64-byte piece; a window of `WINDOW` pieces (2 KiB) keeps it busy, and the ACK's bitmap
  says which pieces after a gap arrived, so only the lost ones are sent again.
- Per-transfer chunk NAKs would put the repair in the transfer layer and every daemon;
  here it is the link's business, every message gains from it (STOP, TASK, loci), and
  a transfer arrives whole or, if the link resets, not at all (its digest still decides).

The line is FIFO, so a lost piece is known for certain as soon as the receiver reports a
piece transmitted after it (`ArqSender.on_ack`); the retransmission timer covers a lost
last piece and a lost ACK.  The timer adapts as TCP's does (smoothed round trip + 4 × its
variation, measured on pieces sent once, kept between `MIN_RETRANSMIT_S` and
`MAX_RETRANSMIT_S`, doubled after each timeout): a short transfer that loses its last piece
waits a few round trips, not a fixed tenth of a second, and a silent far end is not
flooded.  Sequence numbers are 16 bits modulo 65,536, far more than twice the window, so an
old piece is never taken for a new one.  How the two ends agree
on where the numbering starts (SYNC / SYNC-ACK, after either end restarts) is the
transport's business (`protocol.transport.serial`): `reset` is the hook.

This module is pure logic (no I/O, no clock of its own): unit-testable and shared by the
transport and the passive `protocol.transport.serial.LineMonitor`.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, field

SEQ_MODULUS = 1 << 16
WINDOW = 32
"""Pieces in flight per channel; the ACK bitmap covers the 32 after the first missing one."""
DEFAULT_PIECE_BYTES = 64
DEFAULT_RETRANSMIT_S = 0.1
"""The first retransmission timeout, before any round trip was measured."""
MIN_RETRANSMIT_S = 0.02
MAX_RETRANSMIT_S = 1.0


@dataclass(slots=True)
class LinkStats:
    """What the link layer did (both halves of every channel, plus the transport's own counts).

    Attributes:
        pieces_sent: DATA frames written, first transmissions and repeats.
        retransmitted: of those, repeats.
        duplicates: DATA frames received that had been delivered already (ACK lost), dropped.
        out_of_order: DATA frames received after a gap, held until the gap was filled.
        resets: times the numbering restarted because the far end did.
        oversize: reassembled contents over the size limit, dropped.
        acks_sent, syncs_sent: link control frames written.
        unsynced: DATA frames dropped because this end had not yet synchronised.
        late_dropped: G64 frames dropped because they could not reach the far end in time.
        superseded: telemetry frames replaced by a newer one of the same key before sending.
    """

    pieces_sent: int = 0
    retransmitted: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    resets: int = 0
    oversize: int = 0
    acks_sent: int = 0
    syncs_sent: int = 0
    unsynced: int = 0
    late_dropped: int = 0
    superseded: int = 0


@dataclass(slots=True)
class _Outgoing:
    content: bytes
    cut: int = 0
    """Bytes already cut into pieces."""


@dataclass(slots=True, eq=False)
class Piece:
    """One numbered piece of a content, as the sender tracks it."""

    seq: int
    data: bytes
    last: bool
    message: _Outgoing
    acked: bool = False
    sent_at_s: float = -math.inf
    """When its last transmission left the line (loop time); -inf: never sent."""
    stamp: int = -1
    """Order of its last transmission among all of this sender's (-1: never sent)."""
    sends: int = 0
    resend: bool = False


class ArqSender:
    """The sending half of one reliable channel.

    Args:
        piece_bytes: content bytes per DATA frame.
        stats: counters to charge.
        window: pieces in flight (≤ 32, the ACK bitmap's width).
        retransmit_s: the first retransmission timeout (it adapts to the measured round trip).
    """

    def __init__(
        self,
        piece_bytes: int = DEFAULT_PIECE_BYTES,
        stats: LinkStats | None = None,
        *,
        window: int = WINDOW,
        retransmit_s: float = DEFAULT_RETRANSMIT_S,
    ) -> None:
        if piece_bytes < 1 or not 1 <= window <= WINDOW or retransmit_s <= 0:
            raise ValueError("piece_bytes ≥ 1, window 1..32 and retransmit_s > 0 are required")
        self.piece_bytes = piece_bytes
        self.window = window
        self.retransmit_s = retransmit_s
        self._srtt_s: float | None = None
        self._rttvar_s = 0.0
        self.stats = stats if stats is not None else LinkStats()
        self._queue: deque[_Outgoing] = deque()
        self._in_flight: deque[Piece] = deque()
        self._next_seq = 0
        self._stamps = itertools.count()
        self.pending_bytes = 0
        """Content bytes pushed and not yet acknowledged."""

    @property
    def idle(self) -> bool:
        """Nothing queued and nothing waiting for an acknowledgement."""
        return not self._queue and not self._in_flight

    def push(self, content: bytes) -> None:
        """Queue one content (a MESSAGE) for reliable, in-order delivery."""
        if not content:
            raise ValueError("an empty content cannot be sent")
        self._queue.append(_Outgoing(content))
        self.pending_bytes += len(content)

    def _cut(self) -> Piece | None:
        if len(self._in_flight) >= self.window or not self._queue:
            return None
        message = self._queue[0]
        data = message.content[message.cut : message.cut + self.piece_bytes]
        message.cut += len(data)
        last = message.cut >= len(message.content)
        if last:
            self._queue.popleft()
        piece = Piece(self._next_seq, data, last, message)
        self._next_seq = (self._next_seq + 1) % SEQ_MODULUS
        self._in_flight.append(piece)
        return piece

    def next_piece(self, now_s: float) -> Piece | None:
        """What to transmit now: the oldest lost or timed-out piece, else a new one if the
        window allows, else None.  Call `sent` once it is on its way."""
        for piece in self._in_flight:
            if piece.acked:
                continue
            if piece.resend:
                return piece
            if piece.sent_at_s + self.retransmit_s <= now_s:
                if piece.sends:  # a timeout: back off, the far end may be gone or slow
                    self.retransmit_s = min(2 * self.retransmit_s, MAX_RETRANSMIT_S)
                return piece
        return self._cut()

    def sent(self, piece: Piece, finished_s: float) -> None:
        """`piece` was written; its last bit leaves the line at `finished_s`."""
        if piece.stamp >= 0:
            self.stats.retransmitted += 1
        self.stats.pieces_sent += 1
        piece.sent_at_s = finished_s
        piece.stamp = next(self._stamps)
        piece.sends += 1
        piece.resend = False

    def next_timeout_s(self) -> float | None:
        """When the earliest unacknowledged piece times out (None: nothing in flight)."""
        times = [p.sent_at_s for p in self._in_flight if not p.acked and p.stamp >= 0]
        return min(times) + self.retransmit_s if times else None

    def on_ack(self, next_seq: int, received: int, now_s: float) -> bool:
        """Apply an ACK received at `now_s`; False if it acknowledges nothing in flight (stale).

        Every piece before `next_seq` is released; bit i of `received` marks piece
        next_seq + 1 + i as received.  A piece still missing whose last transmission went
        before one the far end has now seen is lost (the line keeps order): marked for resend.
        """
        if not self._in_flight:
            return False
        advance = (next_seq - self._in_flight[0].seq) % SEQ_MODULUS
        if advance > len(self._in_flight):
            return False
        newest: Piece | None = None
        for _ in range(advance):
            piece = self._in_flight.popleft()
            self.pending_bytes -= len(piece.data)
            if not piece.acked and (newest is None or piece.stamp > newest.stamp):
                newest = piece
        for i, piece in enumerate(itertools.islice(self._in_flight, 1, WINDOW + 1)):
            if received >> i & 1 and not piece.acked:
                piece.acked = True
                if newest is None or piece.stamp > newest.stamp:
                    newest = piece
        if newest is None:
            return True
        if newest.sends == 1:  # Karn: a repeated piece's ACK says nothing of the round trip
            self._measured(max(0.0, now_s - newest.sent_at_s))
        for piece in self._in_flight:
            if not piece.acked and 0 <= piece.stamp < newest.stamp:
                piece.resend = True
        return True

    def _measured(self, rtt_s: float) -> None:
        if self._srtt_s is None:
            self._srtt_s, self._rttvar_s = rtt_s, rtt_s / 2
        else:
            self._rttvar_s = 0.75 * self._rttvar_s + 0.25 * abs(self._srtt_s - rtt_s)
            self._srtt_s = 0.875 * self._srtt_s + 0.125 * rtt_s
        rto_s = self._srtt_s + 4 * self._rttvar_s
        self.retransmit_s = min(max(rto_s, MIN_RETRANSMIT_S), MAX_RETRANSMIT_S)

    def reset(self) -> None:
        """The far end restarted: number from 0 again, and send every content it may not have
        whole (any with a piece not yet acknowledged) from its first byte."""
        again: list[_Outgoing] = []
        for piece in self._in_flight:
            if not again or again[-1] is not piece.message:
                again.append(piece.message)
        rest = [m for m in self._queue if not again or m is not again[-1]]
        self._queue = deque(_Outgoing(m.content) for m in (*again, *rest))
        self._in_flight.clear()
        self._next_seq = 0
        self.pending_bytes = sum(len(m.content) for m in self._queue)


@dataclass(slots=True)
class _Assembly:
    content: bytearray = field(default_factory=bytearray)
    discarding: bool = False


class ArqReceiver:
    """The receiving half of one reliable channel: in-order delivery, duplicates dropped.

    Args:
        max_content_bytes: longest content reassembled; longer ones are dropped whole.
        stats: counters to charge.
    """

    def __init__(self, max_content_bytes: int, stats: LinkStats | None = None) -> None:
        self.max_content_bytes = max_content_bytes
        self.stats = stats if stats is not None else LinkStats()
        self._next = 0
        self._early: dict[int, tuple[bool, bytes]] = {}
        self._assembly = _Assembly()

    def accept(self, seq: int, last: bool, piece: bytes) -> list[bytes] | None:
        """Take one DATA piece; returns the contents it completed (in order, maybe none),
        or None if it was a duplicate (an ACK is due either way)."""
        offset = (seq - self._next) % SEQ_MODULUS
        if offset >= WINDOW or seq in self._early:
            self.stats.duplicates += 1
            return None
        if offset > 0:
            self._early[seq] = (last, piece)
            self.stats.out_of_order += 1
            return []
        done: list[bytes] = []
        self._take(last, piece, done)
        self._next = (self._next + 1) % SEQ_MODULUS
        while self._next in self._early:
            self._take(*self._early.pop(self._next), done)
            self._next = (self._next + 1) % SEQ_MODULUS
        return done

    def _take(self, last: bool, piece: bytes, done: list[bytes]) -> None:
        a = self._assembly
        if a.discarding:
            a.discarding = not last
            return
        a.content += piece
        if len(a.content) > self.max_content_bytes:
            self.stats.oversize += 1
            a.content.clear()
            a.discarding = not last
        elif last:
            done.append(bytes(a.content))
            a.content.clear()

    def ack(self) -> tuple[int, int]:
        """(next seq due, bitmap of the pieces after it already held) for an ACK frame."""
        received = 0
        for i in range(WINDOW):
            if (self._next + 1 + i) % SEQ_MODULUS in self._early:
                received |= 1 << i
        return self._next, received

    def reset(self) -> None:
        """The far end restarted: expect piece 0, forget what was half received."""
        self._next = 0
        self._early.clear()
        self._assembly = _Assembly()
