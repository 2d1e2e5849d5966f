"""G64 register map: addresses, atomic cycles, the arm façade, wrap-around, the remote protocol."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.robot import counts_to_deg, deg_to_counts
from protocol.bus import Bus
from protocol.codec import decode, encode
from protocol.codes import Code
from protocol.errors import LinkTimeout, RegisterError
from protocol.g64 import (
    EncoderUnwrapper,
    G64Arm,
    MemoryRegisterMap,
    RemoteRegisterMap,
    counts_to_raw,
    open_register_map,
    serve_register_map,
)
from protocol.g64.registers import DAC_ZERO, ENCODER_ADDRESSES, LIMIT_SWITCH_ADDRESS
from protocol.messages import G64Reply, G64Request
from protocol.transport.memory import MemoryTransport

# Golden vectors (msgpack spec, checkable by hand): a hardware bridge must produce/accept these.
GOLDEN_REQUEST = bytes.fromhex(
    "85a17601a163ab6736342d72657175657374a67265715f696401a67772697465739192ce000af404cc90"
    "a5726561647393ce000af400ce000af401ce000af408"
)
GOLDEN_REPLY = bytes.fromhex(
    "85a17601a163a96736342d7265706c79a67265715f696401a464617461c4031f4005a56572726f72a0"
)


def test_golden_request_and_reply_bytes() -> None:
    request = G64Request(req_id=1, writes=((0xAF404, 0x90),), reads=(0xAF400, 0xAF401, 0xAF408))
    reply = G64Reply(req_id=1, data=bytes([0x1F, 0x40, 0x05]))
    assert encode(request) == GOLDEN_REQUEST and decode(GOLDEN_REQUEST) == request
    assert encode(reply) == GOLDEN_REPLY and decode(GOLDEN_REPLY) == reply


async def test_memory_map_cycles_are_atomic_and_checked() -> None:
    regmap = MemoryRegisterMap()
    assert await regmap.read([0xAF404, 0xAF406, 0xAF504]) == bytes([DAC_ZERO] * 3)
    await regmap.write({0xAF404: 0xFF, 0xAF504: 0x00})
    assert await regmap.read([0xAF404, 0xAF504]) == b"\xff\x00"
    for bad, match in [
        ({0xAF400: 1}, "not writable"),
        ({0xAF406: 256}, "not a byte"),
        ({0xAF406: 1.5}, "not an integer"),
    ]:
        with pytest.raises(RegisterError, match=match):
            await regmap.write({0xAF404: 0x10, **bad})
    assert (await regmap.read([0xAF404]))[0] == 0xFF  # the good half of a bad cycle was not applied
    with pytest.raises(RegisterError, match="not readable"):
        await regmap.read([0x12345])


async def test_arm_cycle_reads_counts_and_limits() -> None:
    regmap = MemoryRegisterMap()
    regmap.poke(
        {
            ENCODER_ADDRESSES[0][0]: 0x1F,
            ENCODER_ADDRESSES[0][1]: 0x40,  # 8000 = 100° base
            ENCODER_ADDRESSES[2][0]: 0x38,
            ENCODER_ADDRESSES[2][1]: 0x40,  # 14400 = 180° elbow
            LIMIT_SWITCH_ADDRESS: 0b101,
        }
    )
    reading = await G64Arm(regmap).cycle((0x90, 0x80, 0x70))
    assert reading.counts == (8000, 0, 14400)
    assert reading.limits == (True, False, True)
    assert await regmap.read([0xAF404, 0xAF406, 0xAF504]) == bytes([0x90, 0x80, 0x70])
    assert np.allclose(counts_to_deg(reading.counts), (100.0, 0.0, 180.0))


def test_degree_helpers_round_trip() -> None:
    q = np.array([[-150.0, -30.0, 90.0], [150.0, 110.0, 180.0]])
    counts = deg_to_counts(q)
    assert counts.tolist() == [[-12000, -2490, 7200], [12000, 9130, 14400]]
    assert np.allclose(counts_to_deg(counts), q)
    assert counts_to_raw(counts)[0].tolist() == [65536 - 12000, 65536 - 2490, 7200]


@settings(deadline=None)  # a loaded 2-core CI box must not fail on timing
@given(
    st.lists(st.tuples(*(st.integers(-3000, 3000) for _ in range(3))), min_size=1, max_size=50),
    st.tuples(*(st.integers(-12000, 12000) for _ in range(3))),
)
def test_unwrapper_follows_motion_across_the_wrap(
    steps: list[tuple[int, int, int]], start: tuple[int, int, int]
) -> None:
    true = np.asarray(start, dtype=np.int64)
    unwrap = EncoderUnwrapper()
    assert unwrap.update(counts_to_raw(true)) == tuple(true)
    for step in steps:
        true = true + np.asarray(step)
        assert unwrap.update(counts_to_raw(true)) == tuple(true)


async def test_remote_map_over_a_bus_with_errors_and_concurrency() -> None:
    async with MemoryTransport("g64") as t:
        backend = MemoryRegisterMap()
        server = asyncio.create_task(
            serve_register_map(Bus(t, party="sim"), backend), name="test.g64.server"
        )
        await Bus(t, party="controller").wait_matched("sim", Code.G64_REQUEST, 5.0)
        try:
            async with RemoteRegisterMap(t, server_party="sim") as remote:
                arm = G64Arm(remote)
                backend.poke({ENCODER_ADDRESSES[1][1]: 83})
                reading = await arm.cycle((0x81, 0x82, 0x83))
                assert reading.counts == (0, 83, 0)
                assert await backend.read([0xAF404, 0xAF406, 0xAF504]) == b"\x81\x82\x83"
                with pytest.raises(RegisterError, match="sim: &AF400 is not writable"):
                    await remote.write({0xAF400: 1})
                many = await asyncio.gather(*(remote.read([0xAF404]) for _ in range(20)))
                assert many == [b"\x81"] * 20
        finally:
            server.cancel()
            await asyncio.gather(server, return_exceptions=True)


async def test_remote_map_times_out_without_a_server() -> None:
    async with MemoryTransport("g64-silent") as t:
        remote = RemoteRegisterMap(t, timeout_s=0.05, retries=1)
        with pytest.raises(LinkTimeout, match="G64 cycle to sim"):
            await remote.read([0xAF400])
        assert remote.timeouts == 2
        await remote.close()


async def test_open_register_map_urls() -> None:
    assert isinstance(open_register_map("memory://"), MemoryRegisterMap)
    remote = open_register_map("memory://g64-url?server=bridge")
    assert isinstance(remote, RemoteRegisterMap) and remote.server_party == "bridge"
    backend = MemoryRegisterMap()
    async with MemoryTransport("g64-url") as t:
        server = asyncio.create_task(
            serve_register_map(Bus(t, party="bridge"), backend), name="test.g64.bridge"
        )
        await Bus(t, party="controller").wait_matched("bridge", Code.G64_REQUEST, 5.0)
        try:
            async with remote:
                assert await remote.read([0xAF406]) == bytes([DAC_ZERO])
        finally:
            server.cancel()
            await asyncio.gather(server, return_exceptions=True)
