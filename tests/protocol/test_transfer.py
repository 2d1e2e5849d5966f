"""Transfers: intact ones are handed over whole; any fault drops them and changes nothing."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.grid import JointGrid
from protocol.errors import DecodeError
from protocol.messages import (
    CONTENT_BLOCKED,
    CONTENT_TRAJECTORY,
    Blocked,
    EndOfFile,
    Message,
    MoveFlags,
    StartOfFile,
    Trajectory,
)
from protocol.transfer import (
    BlockedEncoding,
    Locus,
    LocusMove,
    TransferReceiver,
    TransferSender,
    decode_blocked,
    decode_locus,
    encode_blocked,
    encode_locus,
)


def _blob(rng: np.random.Generator, n: int) -> bytes:
    return rng.integers(0, 256, n, dtype=np.uint8).tobytes()


def test_blocked_round_trip_picks_the_smaller_encoding() -> None:
    grid = JointGrid(5.0)
    sparse = grid.empty()
    sparse[10:14, 5:9, 3:6] = True
    body = encode_blocked(5.0, sparse)
    assert body[0] == BlockedEncoding.DELTA_ZLIB
    step, back = decode_blocked(body)
    assert step == 5.0 and np.array_equal(back, sparse)

    crowded = np.random.default_rng(42).random(grid.shape) < 0.5
    body = encode_blocked(5.0, crowded)
    assert body[0] == BlockedEncoding.BITMAP_ZLIB
    # The bitmap is JointGrid.pack, so either end can use the grid's own codec.
    assert zlib.decompress(body[15:]) == grid.pack(crowded)
    assert np.array_equal(decode_blocked(body)[1], crowded)


def test_one_degree_grid_is_compact() -> None:
    grid = JointGrid(1.0)
    blocked = grid.empty()
    blocked[100:160, 40:100, 20:60] = True  # one obstacle's worth: 144,000 of 3.86 M nodes
    body = encode_blocked(1.0, blocked)
    assert len(body) < 20_000  # vs 483 KB for the raw bitmap
    assert np.array_equal(decode_blocked(body)[1], blocked)


@settings(max_examples=50, deadline=None)
@given(
    step_deg=st.sampled_from([2.5, 5.0, 10.0]),
    density=st.floats(0, 1),
    seed=st.integers(0, 2**32 - 1),
)
def test_blocked_round_trips_for_any_grid(step_deg: float, density: float, seed: int) -> None:
    blocked = np.random.default_rng(seed).random(JointGrid(step_deg).shape) < density
    step, back = decode_blocked(encode_blocked(step_deg, blocked))
    assert step == step_deg and np.array_equal(back, blocked)


def test_blocked_body_must_be_the_grid_it_claims() -> None:
    """A body is refused unless it is exactly a joint grid: a step that divides the joint
    ranges, that step's shape, and a stream that expands to that grid and no further."""
    grid = JointGrid(5.0)
    units = grid.empty()
    units[3, 4, 5] = True
    good = encode_blocked(5.0, units)
    header, stream = good[:15], good[15:]
    n1, n2, n3 = grid.shape
    bitmap = zlib.compress(grid.pack(units))
    padded = bytearray(grid.pack(units))
    padded[-1] |= 1  # a bit past the last node
    for bad, match in [
        (encode_blocked(5.0, np.zeros((2, 3, 4), bool)), "is not the 5° grid"),
        (encode_blocked(7.0, np.zeros((43, 21, 13), bool)), "does not divide"),
        (struct.pack("<BdHHH", 2, math.inf, 1, 1, 1) + stream, "grid step"),
        (struct.pack("<BdHHH", 2, math.nan, n1, n2, n3) + stream, "grid step"),
        (header + stream + b"\x00", "trailed"),
        (struct.pack("<BdHHH", 1, 5.0, n1, n2, n3) + bitmap + b"junk", "trailed"),
        (struct.pack("<BdHHH", 1, 5.0, n1, n2, n3) + zlib.compress(bytes(padded)), "past the"),
    ]:
        with pytest.raises(DecodeError, match=match):
            decode_blocked(bad)


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(st.binary(max_size=100))
def test_blocked_garbage_raises_decode_error(data: bytes) -> None:
    try:
        decode_blocked(data)
    except DecodeError:
        pass


def test_blocked_bad_bodies() -> None:
    good = encode_blocked(5.0, JointGrid(5.0).empty() | True)
    for bad, match in [
        (good[:10], "shorter than its header"),
        (b"\x07" + good[1:], "unknown encoding"),
        (good[:-3], "truncated"),
        (good[:15] + b"not zlib", "bad zlib"),
    ]:
        with pytest.raises(DecodeError, match=match):
            decode_blocked(bad)


def test_locus_round_trip_and_errors() -> None:
    locus = Locus(
        path_id=7,
        task_id=3,
        moves=(
            LocusMove((0.0, 0.0, 180.0)),
            LocusMove((30.0, 20.0, 150.0), MoveFlags.IRRELEVANT | MoveFlags.CHANGE_LUT, 0.5),
        ),
    )
    assert decode_locus(encode_locus(locus)) == locus
    with pytest.raises(DecodeError, match="number rows"):
        decode_locus(b"\x84\xa1v\x01\xa7path_id\x01\xa7task_id\x00\xa5moves\x91\x92\x01\x02")
    with pytest.raises(DecodeError, match="not msgpack"):
        decode_locus(b"\xc1")


def _transfer(
    sender: TransferSender, body: bytes, chunk: int = 100, content: str = CONTENT_BLOCKED
) -> list[Message]:
    return sender.messages(content, body, chunk_bytes=chunk)


def test_intact_transfer_is_handed_over_once_at_eof() -> None:
    body = _blob(np.random.default_rng(1), 1000)
    msgs = _transfer(TransferSender(), body)
    assert len(msgs) == 12 and isinstance(msgs[0], StartOfFile) and isinstance(msgs[-1], EndOfFile)
    rx = TransferReceiver(CONTENT_BLOCKED)
    results = [rx.offer(m) for m in msgs]
    assert results[:-1] == [None] * 11 and results[-1] == body
    assert rx.stats.completed == 1 and rx.stats.dropped == 0


def test_sof_then_eof_is_an_empty_body() -> None:
    msgs = _transfer(TransferSender(), b"")
    assert [type(m) for m in msgs] == [StartOfFile, EndOfFile]
    rx = TransferReceiver(CONTENT_BLOCKED)
    assert rx.offer(msgs[0]) is None and rx.offer(msgs[1]) == b""


def test_ids_are_fresh_and_chunk_type_follows_content() -> None:
    tx = TransferSender()
    a, b = _transfer(tx, b"x"), _transfer(tx, b"y", content=CONTENT_TRAJECTORY)
    assert a[0].transfer_id != b[0].transfer_id  # type: ignore[attr-defined]
    assert isinstance(a[1], Blocked) and isinstance(b[1], Trajectory)
    with pytest.raises(ValueError, match="unknown transfer content"):
        tx.messages("photos", b"")


def _faults(msgs: list[Message]) -> dict[str, list[Message]]:
    chunk = msgs[3]
    assert isinstance(chunk, Blocked)
    flipped = Blocked(chunk.transfer_id, chunk.seq, bytes([chunk.data[0] ^ 1]) + chunk.data[1:])
    return {
        "lost": msgs[:3] + msgs[4:],
        "duplicated": msgs[:4] + [msgs[3]] + msgs[4:],
        "reordered": msgs[:3] + [msgs[4], msgs[3]] + msgs[5:],
        "corrupt": msgs[:3] + [flipped] + msgs[4:],
        "no-eof-then-new-sof": msgs[:-1] + msgs[:1],
        "eof-of-another": msgs[:-1] + [EndOfFile(msgs[0].transfer_id + 1)],  # type: ignore[attr-defined]
    }


@pytest.mark.parametrize(
    "fault", ["lost", "duplicated", "reordered", "corrupt", "no-eof-then-new-sof", "eof-of-another"]
)
def test_faulty_transfer_is_dropped_with_a_reason(fault: str) -> None:
    body = _blob(np.random.default_rng(2), 700)
    rx = TransferReceiver(CONTENT_BLOCKED)
    results = [rx.offer(m) for m in _faults(_transfer(TransferSender(), body))[fault]]
    assert all(r is None for r in results)
    assert rx.stats.completed == 0 and rx.stats.dropped == 1
    assert rx.stats.last_error is not None


def test_new_sof_drops_the_old_and_the_new_one_completes() -> None:
    tx, rx = TransferSender(), TransferReceiver(CONTENT_BLOCKED)
    first, second = _transfer(tx, b"a" * 500), _transfer(tx, b"b" * 300)
    out = [rx.offer(m) for m in first[:3] + second]
    assert out[-1] == b"b" * 300
    assert rx.stats.dropped == 1 and "superseded" in rx.stats.reasons


@settings(max_examples=60, deadline=None)
@given(cut=st.integers(0, 11), seed=st.integers(0, 1000))
def test_interrupted_transfer_leaves_the_last_complete_state(cut: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    tx, rx = TransferSender(), TransferReceiver(CONTENT_BLOCKED)
    state = b"".join(r for m in _transfer(tx, b"old state") if (r := rx.offer(m)) is not None)
    interrupted = _transfer(tx, _blob(rng, 1000))[:cut]  # SOF + some chunks, never its EOF
    for msg in interrupted:
        assert rx.offer(msg) is None
    assert state == b"old state"
    final = _transfer(tx, b"new state")  # the next transfer still gets through
    assert [rx.offer(m) for m in final][-1] == b"new state"


def test_stray_messages_are_ignored_and_counted() -> None:
    rx = TransferReceiver(CONTENT_BLOCKED)
    assert rx.offer(Blocked(5, 0, b"x")) is None
    assert rx.offer(EndOfFile(5)) is None
    assert rx.offer(_transfer(TransferSender(), b"t", content=CONTENT_TRAJECTORY)[0]) is None
    assert rx.stats.ignored == 3 and rx.stats.dropped == 0
