"""`workcell up --record`: the whole cell recorded; every key has its channel and schema, and
the recorded run replayed into a fresh planner gives the same world models, and plans."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from protocol.codes import Code
from protocol.keys import parse
from protocol.runtime import open_bus
from services.planner.config import PlannerConfig
from services.recorder.offline import report_from
from services.recorder.replay import replay
from services.recorder.schemas import DERIVED, KIND, WIRE, wire_schema_name
from tests.e2e.conftest import SHORT_DEMO
from tests.processes import ROOT
from tests.recorder.helpers import guarded_router, planner_up, start_planner, until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

RECORDED_CELL = "e2e-rec"
RUN_S = 30.0
"""Long enough for the short demo's can to arrive and go: several re-plans."""


def read_channels(path: Path) -> tuple[dict[str, tuple[str, str, int]], dict[str, int]]:
    """Every channel's topic → (kind, schema name, messages); and the messages of each derived
    topic that are complete transfers (worlds, loci) counted by the recorder."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = summary.statistics.channel_message_counts
        channels = {
            c.topic: (c.metadata[KIND], summary.schemas[c.schema_id].name, counts[c.id])
            for c in summary.channels.values()
        }
        worlds = sum(1 for _ in reader.iter_messages(topics=[f"/{RECORDED_CELL}/vision/world"]))
    return channels, {"worlds": worlds}


async def test_up_record_then_replay_into_a_fresh_planner(tcp_port: int, tmp_path: Path) -> None:
    path, live_report = tmp_path / "run.mcap", tmp_path / "live.json"
    args = ["--scenario", str(SHORT_DEMO), "--no-calibrate", "--duration", str(RUN_S)]
    args += ["--cell", RECORDED_CELL, "--record", str(path), "--report", str(live_report)]
    up = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "services.cli", "up", *args, cwd=ROOT,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
    )  # fmt: skip
    try:
        async with asyncio.timeout(RUN_S + 120):
            output = (await up.communicate())[0].decode(errors="replace")
    finally:
        if up.returncode is None:
            up.kill()
            await up.wait()
    assert up.returncode == 0, output[-3000:]

    channels, complete = read_channels(path)
    wire = {topic: v for topic, v in channels.items() if v[0] == WIRE}
    for topic, (_, schema, count) in wire.items():
        assert schema == wire_schema_name(parse(topic).code) and count > 0, topic
    heard = {(k.sender, k.recipient, k.code) for k in map(parse, wire)}
    for expected in [
        ("sim", "vision", Code.FRAME),
        ("controller", "planner", Code.STATE),
        ("controller", "sim", Code.G64_REQUEST),
        ("vision", "planner", Code.END_OF_FILE),
        ("vision", "planner", Code.ENVIRONMENT_CHANGED),
        ("planner", "controller", Code.TRAJECTORY),
        ("operator", "planner", Code.TASK),
    ]:
        assert expected in heard, expected
    derived = {topic: v[1] for topic, v in channels.items() if v[0] == DERIVED}
    assert derived[f"/{RECORDED_CELL}/camera/image"] == "foxglove.RawImage"
    assert derived[f"/{RECORDED_CELL}/arm/joint_state"] == "workcell.JointState"
    loci = wire[f"workcell/{RECORDED_CELL}/planner/controller/end-of-file"][2]
    assert complete["worlds"] == wire[f"workcell/{RECORDED_CELL}/vision/planner/end-of-file"][2]
    assert complete["worlds"] >= 2 and loci >= 2  # the can came, and the cell re-planned

    # `workcell report` from the recording tells the run as `--report` told it live.
    live, recorded = json.loads(live_report.read_text()), report_from(path)[0]
    for run in (live, recorded):
        assert run["collisions"] == []
    assert [r["new_path_id"] for r in recorded["replans"]] == [
        r["new_path_id"] for r in live["replans"]
    ]
    assert [m["path_id"] for m in recorded["moves"]] == [m["path_id"] for m in live["moves"]]
    assert recorded["task_results"] == live["task_results"]

    # What the live planner heard (vision, the controller, the operator), into a fresh one,
    # on another router and cell: the same worlds, and plans in them.
    async with (
        guarded_router(tcp_port, "replayed") as config,
        open_bus(config, "planner") as planner_bus,
        asyncio.TaskGroup() as tg,
    ):
        fresh, loops = start_planner(PlannerConfig(), planner_bus, tg)
        await planner_up(config)
        parties = frozenset({"vision", "controller", "operator"})
        stats = await replay(config, path, only=parties)
        assert set(stats.sent) == parties
        await until(lambda: fresh.stats.worlds >= complete["worlds"], "the fresh planner's worlds")
        await until(lambda: fresh.stats.loci >= 1, "the fresh planner's loci")
        for loop in loops:
            loop.cancel()
    assert fresh.stats.worlds == complete["worlds"] and not fresh.stats.rejected
    # Not necessarily as many loci: a world that arrives while a plan is being made is
    # planned in at once (one locus where the live planner may have sent two), and then the
    # replayed VIA-POINTs name path ids the fresh planner never sent; how the replay
    # interleaves with its planning depends on the machine's load.
    assert 1 <= fresh.stats.loci <= loci, fresh.stats
