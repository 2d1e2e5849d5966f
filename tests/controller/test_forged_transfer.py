"""A forged start-of-file from another party never drops the planner's locus in flight
(issue 12: the controller hears transfers from any sender, and before, one open transfer
for all of them meant another party's SOF superseded the planner's)."""

from __future__ import annotations

from protocol.messages import CONTENT_TRAJECTORY, State
from protocol.transfer import TransferSender, encode_locus
from tests.controller.helpers import FIG_7_6, locus, open_rig


async def test_a_forged_sof_mid_transfer_leaves_the_planners_locus_intact() -> None:
    async with open_rig() as rig:
        await rig.sim_sleep(0.1)
        msgs = TransferSender(first_id=60).messages(
            CONTENT_TRAJECTORY, encode_locus(locus(12, FIG_7_6)), 16
        )
        forged = TransferSender(first_id=60).messages(CONTENT_TRAJECTORY, b"\x00" * 40, 16)
        assert len(msgs) > 3
        for m in msgs[:2]:
            await rig.planner.send("controller", m)
        await rig.vision.send("controller", forged[0])  # another party, the same transfer id
        for m in msgs[2:]:
            await rig.planner.send("controller", m)
        await rig.until(
            lambda: any(isinstance(s, State) and s.path_id == 12 for s in rig.received(State))
        )
        assert rig.app.receiver.stats.completed == 1 and rig.app.receiver.stats.dropped == 0
