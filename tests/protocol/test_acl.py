"""Access control on a real router (router-mode session, the generated ACL) and real clients.

Every "cannot" below is paired with a "can" sent afterwards on the same path, so a test
fails if the router let the forgery through: the forged message would arrive first.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
from collections.abc import AsyncIterator, Sequence
from contextlib import AsyncExitStack, asynccontextmanager
from pathlib import Path

import pytest

from protocol.acl import OBSERVER, ROLES, SENDS, access_control, may_send, router_options
from protocol.bus import Bus
from protocol.codec import encode
from protocol.codes import PARTIES, Code
from protocol.credentials import (
    Credentials,
    credentials_from,
    ensure_users,
    format_users,
    parse_users,
    read_users,
    user_name,
    users_file,
)
from protocol.errors import LinkTimeout, TransportError
from protocol.keys import alive, everything, key
from protocol.messages import AllClear, G64Request, Stop
from protocol.runtime import BusConfig, add_bus_arguments, bus_config_from_args
from protocol.transport.base import Sample
from protocol.transport.zenoh import ZenohTransport

CELL = "acl"
TIMEOUT_S = 10.0


@asynccontextmanager
async def guarded_router(
    port: int, users: Path, cells: Sequence[str] = (CELL,)
) -> AsyncIterator[ZenohTransport]:
    """The cell's router as `workcell router` runs it: usrpwd from `users`, the generated ACL."""
    options = router_options(cells, str(users))
    async with ZenohTransport("router", listen=[f"tcp/127.0.0.1:{port}"], options=options) as r:
        yield r


def party(port: int, credentials: Credentials | None) -> ZenohTransport:
    return ZenohTransport("client", connect=[f"tcp/127.0.0.1:{port}"], credentials=credentials)


@pytest.fixture
def users(private_state_dir: Path) -> Path:
    path = users_file(CELL)
    ensure_users(path, CELL, ROLES)
    return path


def login(users: Path, role: str, cell: str = CELL) -> Credentials:
    return credentials_from(users, user_name(cell, role))


class Seen:
    """What one subscription received, in order, and a way to wait for a sample."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self._changed = asyncio.Condition()

    @property
    def keys(self) -> list[str]:
        return [sample.key for sample in self.samples]

    async def collect(self, samples: AsyncIterator[Sample]) -> None:
        async for sample in samples:
            async with self._changed:
                self.samples.append(sample)
                self._changed.notify_all()

    async def wait_for(self, wanted: str, payload: bytes | None = None) -> None:
        def seen() -> bool:
            return any(s.key == wanted and payload in (None, s.payload) for s in self.samples)

        async with asyncio.timeout(TIMEOUT_S), self._changed:
            await self._changed.wait_for(seen)


async def fence(transport: ZenohTransport, cell: str = CELL) -> None:
    """Return once the router has handled everything `transport` sent before: a liveliness
    query's replies end only after the router has read the query, which came after them."""
    query = alive(cell, "*")
    await asyncio.to_thread(lambda: list(transport.session.liveliness().get(query, timeout=5.0)))


def test_the_table_is_the_catalogue() -> None:
    """Every sender and recipient is a party; the observer sends nothing; G64 only between
    the controller and its server; STOP and the locus only from the planner."""
    assert set(SENDS) <= set(PARTIES)
    assert all(set(row) <= set(PARTIES) for row in SENDS.values())
    assert OBSERVER not in SENDS
    senders = {
        c: {s for s, row in SENDS.items() for codes in row.values() if c in codes} for c in Code
    }
    assert senders[Code.G64_REQUEST] == {"controller"}
    assert senders[Code.G64_REPLY] == {"sim", "bridge"}
    assert senders[Code.STOP] == senders[Code.TRAJECTORY] == {"planner"}
    assert senders[Code.TASK] == {"operator"}
    assert senders[Code.WORLD_REQUEST] == {"planner"}
    assert all(senders[code] for code in Code), "a catalogued message nobody may send"
    assert may_send("controller", "sim", Code.G64_REQUEST)
    assert not may_send("vision", "controller", Code.STOP)


def test_the_acl_denies_by_default_and_names_each_cell() -> None:
    acl = access_control(["a", "b"])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    users = {name for subject in acl["subjects"] for name in subject["usernames"]}
    assert users == {user_name(c, r) for c in ("a", "b") for r in ROLES}
    keys = [k for rule in acl["rules"] for k in rule["key_exprs"]]
    assert all(k.startswith(("workcell/a/", "workcell/b/")) for k in keys), keys
    with pytest.raises(ValueError):
        access_control([])


def test_credentials_are_private_and_kept(private_state_dir: Path) -> None:
    path = users_file(CELL)
    first = ensure_users(path, CELL, ROLES)
    assert path.stat().st_mode & 0o777 == 0o600
    assert path.parent.stat().st_mode & 0o777 == 0o700
    assert ensure_users(path, CELL, ROLES) == first  # made once, then read
    assert len(set(first.values())) == len(ROLES)
    assert "password" not in repr(login(path, "vision")).replace("password=***", "")
    with pytest.raises(ValueError, match="expected user:password"):
        parse_users("vision@acl\n", "f")


async def test_a_session_without_valid_credentials_cannot_open(tcp_port: int, users: Path) -> None:
    wrong = Credentials(user_name(CELL, "planner"), "not-the-password")
    async with guarded_router(tcp_port, users):
        for credentials in (None, wrong):
            with pytest.raises(TransportError, match="cannot open zenoh session"):
                await party(tcp_port, credentials).open()
        async with (
            party(tcp_port, login(users, "planner")) as planner,  # the right one does
            party(tcp_port, login(users, "controller")) as controller,
            ZenohTransport("peer", connect=[f"tcp/127.0.0.1:{tcp_port}"]) as stranger,
            stranger.subscribe("workcell/**"),
        ):
            # a peer opens alone (zenoh peers outlive a failed connect), joined to nothing:
            # the planner's STOP finds no subscriber in it, and it hears nothing
            planner_bus = Bus(planner, cell=CELL, party="planner")
            with pytest.raises(LinkTimeout):
                await planner_bus.wait_matched("controller", Code.STOP, 1.0)
            async with controller.subscribe(key(CELL, "planner", "controller", Code.STOP)) as inbox:
                await planner_bus.wait_matched("controller", Code.STOP, TIMEOUT_S)
                await planner_bus.send("controller", Stop("real"))
                async with asyncio.timeout(TIMEOUT_S):
                    assert (await anext(inbox)).key.endswith("/stop")
            assert stranger.stats.received == 0, "a stranger heard the cell"


async def test_vision_cannot_forge_the_planner_the_controller_or_its_liveliness(
    tcp_port: int, users: Path
) -> None:
    controller_seen, sim_seen = Seen(), Seen()
    async with AsyncExitStack() as stack:
        await stack.enter_async_context(guarded_router(tcp_port, users))
        vision, planner, controller, sim = [
            await stack.enter_async_context(party(tcp_port, login(users, role)))
            for role in ("vision", "planner", "controller", "sim")
        ]
        inbox = await stack.enter_async_context(
            controller.subscribe(f"workcell/{CELL}/*/controller/*")
        )
        g64 = await stack.enter_async_context(sim.subscribe(f"workcell/{CELL}/*/sim/*"))
        tokens = await stack.enter_async_context(controller.watch_liveliness(alive(CELL, "*")))
        collectors = [
            asyncio.create_task(controller_seen.collect(inbox), name="test.controller"),
            asyncio.create_task(sim_seen.collect(g64), name="test.sim"),
        ]
        try:
            marker = key(CELL, "vision", "controller", Code.ALL_CLEAR)
            vision_bus = Bus(vision, cell=CELL, party="vision")
            await vision_bus.wait_matched("controller", Code.ALL_CLEAR, TIMEOUT_S)
            # vision forges the planner's STOP and locus and the controller's bus cycle ...
            stop = key(CELL, "planner", "controller", Code.STOP)
            request = key(CELL, "controller", "sim", Code.G64_REQUEST)
            await vision.publish(stop, encode(Stop("forged")))
            await vision.publish(key(CELL, "planner", "controller", Code.TRAJECTORY), b"forged")
            await vision.publish(request, encode(G64Request(1, ((0xAF404, 255),), ())))
            await vision.publish(key(CELL, "vision", "controller", Code.STOP), b"uncatalogued")
            # ... then says something it may, on the same session: it arrives after them
            await vision_bus.send("controller", AllClear(1.0))
            await controller_seen.wait_for(marker)
            assert controller_seen.keys == [marker]
            # the real planner's STOP and the real controller's bus cycle do arrive
            await planner.publish(stop, encode(Stop("real")))
            await controller.publish(request, encode(G64Request(2, ((0xAF404, 128),), ())))
            await controller_seen.wait_for(stop)
            await sim_seen.wait_for(request)
            assert controller_seen.keys == [marker, stop] and sim_seen.keys == [request]
        finally:
            for task in collectors:
                task.cancel()
            await asyncio.gather(*collectors, return_exceptions=True)

        # vision's forged planner token cannot hide the planner's death
        async with vision.liveliness_token(alive(CELL, "planner")):
            async with planner.liveliness_token(alive(CELL, "planner")):
                assert await next_change(tokens, alive(CELL, "planner")) is True
            assert await next_change(tokens, alive(CELL, "planner")) is False


async def next_change(changes: AsyncIterator[tuple[str, bool]], token: str) -> bool:
    async with asyncio.timeout(TIMEOUT_S):
        async for name, is_alive in changes:
            if name == token:
                return is_alive
    raise AssertionError("liveliness watch ended")


async def test_the_observer_receives_everything_but_cannot_put_or_announce(
    tcp_port: int, users: Path
) -> None:
    observed, controller_seen, planner_seen = Seen(), Seen(), Seen()
    async with AsyncExitStack() as stack:
        await stack.enter_async_context(guarded_router(tcp_port, users))
        observer, planner, controller, operator = [
            await stack.enter_async_context(party(tcp_port, login(users, role)))
            for role in (OBSERVER, "planner", "controller", "operator")
        ]
        everything_seen = await stack.enter_async_context(observer.subscribe(everything(CELL)))
        own = f"workcell/{CELL}/*/controller/*"
        inbox = await stack.enter_async_context(controller.subscribe(own))
        tasks = await stack.enter_async_context(planner.subscribe(f"workcell/{CELL}/*/planner/*"))
        tokens = await stack.enter_async_context(controller.watch_liveliness(alive(CELL, "*")))
        collectors = [
            asyncio.create_task(observed.collect(everything_seen), name="test.observer"),
            asyncio.create_task(controller_seen.collect(inbox), name="test.controller"),
            asyncio.create_task(planner_seen.collect(tasks), name="test.planner"),
        ]
        try:
            stop = key(CELL, "planner", "controller", Code.STOP)
            planner_bus = Bus(planner, cell=CELL, party="planner")
            await planner_bus.wait_matched("controller", Code.STOP, TIMEOUT_S)
            task_key = key(CELL, "operator", "planner", Code.TASK)
            # the observer tries to command, and to pass for the operator
            await observer.publish(stop, encode(Stop("observer")))
            await observer.publish(task_key, b"forged")
            async with observer.liveliness_token(alive(CELL, "operator")):
                await fence(observer)
                await planner_bus.send("controller", Stop("real"))
                await operator.publish(task_key, b"real")
                await controller_seen.wait_for(stop)
                await planner_seen.wait_for(task_key, b"real")
                await observed.wait_for(stop)  # the observer hears the cell
                assert controller_seen.keys == [stop], controller_seen.keys
                assert [s.payload for s in planner_seen.samples] == [b"real"]
                async with operator.liveliness_token(alive(CELL, "operator")):
                    assert await next_change(tokens, alive(CELL, "operator")) is True
                # the observer's token was never declared: the operator's going is seen
                assert await next_change(tokens, alive(CELL, "operator")) is False
        finally:
            for task in collectors:
                task.cancel()
            await asyncio.gather(*collectors, return_exceptions=True)


@pytest.fixture
def both_cells(users: Path) -> Path:
    """One dictionary for a router serving CELL and "other"."""
    other = users_file("other")
    both = users.parent / "both"
    both.write_text(format_users(read_users(users) | ensure_users(other, "other", ROLES)))
    return both


async def test_a_party_of_one_cell_cannot_command_another_cell_on_the_same_router(
    tcp_port: int, users: Path, both_cells: Path
) -> None:
    other = users_file("other")
    controller_seen = Seen()
    async with AsyncExitStack() as stack:
        await stack.enter_async_context(guarded_router(tcp_port, both_cells, (CELL, "other")))
        intruder = await stack.enter_async_context(
            party(tcp_port, login(other, "planner", "other"))
        )
        planner, controller = [
            await stack.enter_async_context(party(tcp_port, login(users, role)))
            for role in ("planner", "controller")
        ]
        own = f"workcell/{CELL}/*/controller/*"
        inbox = await stack.enter_async_context(controller.subscribe(own))
        collector = asyncio.create_task(controller_seen.collect(inbox), name="test.controller")
        try:
            stop = key(CELL, "planner", "controller", Code.STOP)
            planner_bus = Bus(planner, cell=CELL, party="planner")
            await planner_bus.wait_matched("controller", Code.STOP, TIMEOUT_S)
            await intruder.publish(stop, encode(Stop("from the other cell")))
            await fence(intruder, "other")
            await planner_bus.send("controller", Stop("real"))
            await controller_seen.wait_for(stop)
            assert controller_seen.keys == [stop]
        finally:
            collector.cancel()
            await asyncio.gather(collector, return_exceptions=True)


def test_acl_json_round_trips() -> None:
    """The config is plain JSON (zenoh reads it as JSON5)."""
    assert json.loads(json.dumps(access_control([CELL]))) == access_control([CELL])


def test_bus_config_is_parsed_once_and_finds_each_partys_credentials(
    users: Path, tmp_path: Path
) -> None:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    config = bus_config_from_args(
        parser.parse_args(
            ["--connect", "tcp/127.0.0.1:7447", "--cell", CELL, "--link", "sim=memory://x"]
        )
    )
    assert config.links == (("sim", "memory://x"),) and config.zenoh_mode == "client"
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.cell = "other"  # type: ignore[misc]
    assert config.credentials_for("vision") == login(users, "vision")  # the cell's own file
    observer = dataclasses.replace(config, user=user_name(CELL, OBSERVER))
    assert observer.credentials_for("operator") == login(users, OBSERVER)
    assert dataclasses.replace(config, auth=False).credentials_for("vision") is None
    assert dataclasses.replace(config, cell="nobody").credentials_for("vision") is None  # no file
    missing = dataclasses.replace(config, credentials=tmp_path / "absent")
    with pytest.raises(TransportError, match="credentials of vision@acl"):
        missing.credentials_for("vision")
    with pytest.raises(ValueError, match="bus mode"):
        BusConfig(mode="router")
