"""After a real collision stop (§9.6), on real processes and a real router: the arm meets a
post the camera cannot see, stops, backs off along its path and holds; the planner re-plans
the task from there; the second meeting is not recovered from (`recovery.max_per_task` 1):
the arm stays stopped at zero drive and the task fails with the collision."""

from __future__ import annotations

import pytest

from protocol.codes import Code
from protocol.messages import State, Task, TaskResult
from services.cellup.runner import Cell, CellOptions
from tests.e2e.conftest import FAST_START, HERE, next_message

pytestmark = pytest.mark.slow

POST = HERE / "unseen_post.toml"
TASK = Task(task_id=1, goal_deg=(-90.0, 20.0, 150.0))


def _mode(mode: str) -> object:
    return lambda m: isinstance(m, State) and m.mode == mode


async def test_a_collision_stop_backs_off_re_plans_and_gives_up_after_the_second() -> None:
    async with Cell(CellOptions(scenario=POST, extra=FAST_START, cell="e2e-recovery")) as cell:
        async with cell.messages(Code.STATE, Code.TASK_RESULT) as seen:
            assert (await cell.request_task(TASK)).ok
            first_locus = len(cell.recorder.history)
            await next_message(seen, _mode("stopped"), 30, "the collision stop")
            await next_message(seen, _mode("backing-off"), 10, "the arm backing off")
            held = await next_message(seen, _mode("holding"), 15, "the arm holding, backed off")
            assert isinstance(held, State)
            following = await next_message(seen, _mode("following"), 10, "the re-planned path")
            assert isinstance(following, State) and following.path_id > 0
            assert len(cell.recorder.history) > first_locus  # a new locus, the same task
            await next_message(seen, _mode("stopped"), 30, "the second collision stop")
            failed = await next_message(
                seen,
                lambda m: isinstance(m, TaskResult) and m.task_id == TASK.task_id,
                15,
                "the task failing",
            )
            assert isinstance(failed, TaskResult) and not failed.ok
            assert "collision" in failed.reason
            settled = await next_message(seen, lambda m: isinstance(m, State), 5, "STATE")
            assert isinstance(settled, State) and settled.mode == "stopped"
            assert settled.dacs == (0x80, 0x80, 0x80)
        report = cell.report()
    posts = [c for c in report["collisions"] if c["obstacle"] == "post"]
    # Driven into it twice (the two stops above).  A stopped arm at zero drive can still
    # slide along the post under the balance spring (a loaded run: the shoulder rose 9°),
    # which the sim counts as a further contact episode: at least two contacts, all shallow.
    assert len(posts) >= 2, report["collisions"]
    assert max(c["depth_mm"] for c in posts) < 5.0, posts
