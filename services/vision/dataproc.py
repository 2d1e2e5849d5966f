"""The Data Processor (§4.5, §5.2): obstacle models → BLOCKED units → the transfer body.

In 1990 it moved from the main computer to the vision computer so that detection, path
planning and control ran in parallel; here too it runs in the vision daemon (off the
event loop, in a worker thread).  The transform itself is the cell model's
(`cell.cspace.blocked_units`), conservative and gap-free.  An empty bench gives an empty
body: the transfer is then START-OF-FILE immediately followed by END-OF-FILE (§3.4b).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

from cell.cspace import blocked_units

from cell.grid import JointGrid
from cell.obstacles import Obstacle
from cell.robot import RobotModel
from protocol.transfer import encode_blocked
from services.vision.config import DataConfig

log = logging.getLogger(__name__)


class DataProcessor:
    """Turns the obstacle models of one picture into the BLOCKED transfer body.

    Args:
        cfg: grid step and transform method.
        model: the robot's collision model.
    """

    def __init__(self, cfg: DataConfig, model: RobotModel | None = None) -> None:
        self.cfg = cfg
        self.grid = JointGrid(cfg.step_deg)
        self.model = RobotModel() if model is None else model
        self.last_transform_s = 0.0

    def body(self, obstacles: Sequence[Obstacle]) -> bytes:
        """`encode_blocked(step, units)`, or b"" when there is nothing on the bench."""
        if not obstacles:
            return b""
        start = time.perf_counter()
        units = blocked_units(list(obstacles), self.grid, self.model, method=self.cfg.method)
        self.last_transform_s = time.perf_counter() - start
        log.debug(
            "%d obstacle(s) → %d BLOCKED units in %.1f ms",
            len(obstacles),
            int(units.sum()),
            1e3 * self.last_transform_s,
        )
        return encode_blocked(self.grid.step_deg, units)
