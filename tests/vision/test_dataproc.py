"""The Data Processor: obstacle models → BLOCKED units → the transfer body."""

from __future__ import annotations

import numpy as np

from cell.cspace import blocked_units
from cell.obstacles import Box, Cylinder
from protocol.transfer import decode_blocked
from services.vision.config import DataConfig
from services.vision.dataproc import DataProcessor

CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0)
BOX = Box(centre_mm=(-120.0, 250.0), size_mm=(110.0, 55.0, 35.0))


def test_an_empty_bench_is_an_empty_body() -> None:
    assert DataProcessor(DataConfig()).body([]) == b""


def test_the_body_is_the_union_of_every_obstacles_units() -> None:
    dp = DataProcessor(DataConfig(step_deg=10.0, method="slices"))
    step, blocked = decode_blocked(dp.body([CAN, BOX]))
    assert step == 10.0
    together = blocked_units([CAN, BOX], dp.grid, method="slices")
    assert np.array_equal(blocked, together)
    assert blocked.sum() > max(dp.units(CAN).sum(), dp.units(BOX).sum())


def test_unchanged_obstacles_come_from_the_cache() -> None:
    dp = DataProcessor(DataConfig(step_deg=10.0, method="slices"), cache_size=1)
    first = dp.units(CAN)
    assert dp.units(CAN) is first
    dp.units(BOX)  # evicts the can
    assert dp.units(CAN) is not first
    assert np.array_equal(dp.units(CAN), first)
