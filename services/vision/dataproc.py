"""The Data Processor (§4.5, §5.2): obstacle models → BLOCKED units → the transfer body.

In 1990 it moved from the main computer to the vision computer so that detection, path
planning and control ran in parallel; here too it runs in the vision daemon (off the
event loop, in a worker thread).  The transform itself is the cell model's
(`cell.cspace.blocked_units`), conservative and gap-free.  A unit is BLOCKED if the
robot meets *any* obstacle in it, so the picture's units are the union of each
obstacle's; each obstacle's are cached, and an object that did not move (the tracker
keeps its model) costs nothing when another one appears.  An empty bench gives an empty
body: the transfer is then START-OF-FILE immediately followed by END-OF-FILE (§3.4b).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np

from cell.cspace import blocked_units
from cell.grid import BoolArray, JointGrid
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
        cache_size: obstacle models whose units are kept.
    """

    def __init__(
        self, cfg: DataConfig, model: RobotModel | None = None, cache_size: int = 32
    ) -> None:
        self.cfg = cfg
        self.grid = JointGrid(cfg.step_deg)
        self.model = RobotModel() if model is None else model
        self.cache_size = cache_size
        self.last_transform_s = 0.0
        self._cache: OrderedDict[Obstacle, BoolArray] = OrderedDict()

    def units(self, obstacle: Obstacle) -> BoolArray:
        """One obstacle's BLOCKED units, from the cache when it was seen before."""
        hit = self._cache.get(obstacle)
        if hit is not None:
            self._cache.move_to_end(obstacle)
            return hit
        units = blocked_units([obstacle], self.grid, self.model, method=self.cfg.method)
        self._cache[obstacle] = units
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return units

    def body(self, obstacles: Sequence[Obstacle]) -> bytes:
        """`encode_blocked(step, units)`, or b"" when there is nothing on the bench."""
        if not obstacles:
            return b""
        start = time.perf_counter()
        units = np.logical_or.reduce([self.units(o) for o in obstacles])
        self.last_transform_s = time.perf_counter() - start
        log.debug(
            "%d obstacle(s) → %d BLOCKED units in %.1f ms",
            len(obstacles),
            int(units.sum()),
            1e3 * self.last_transform_s,
        )
        return encode_blocked(self.grid.step_deg, units)
