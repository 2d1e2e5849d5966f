"""Sim test helpers shared by the register-map and serial-bridge tests."""

from __future__ import annotations

import dataclasses

from protocol.g64.registers import ENCODER_ADDRESSES
from sim.params import CurrentSensorParams, JointRangeParams, PlantParams
from sim.plant import Plant

ENCODERS = [a for pair in ENCODER_ADDRESSES for a in pair]
"""Every encoder byte address, hi before lo, base first."""


def quiet_plant(start_deg: tuple[float, float, float] = (0.0, 0.0, 180.0)) -> Plant:
    """A plant without current noise whose encoders read 0 at 0° (golden bytes are exact)."""
    params = dataclasses.replace(
        PlantParams(),
        start_deg=start_deg,
        current=CurrentSensorParams(noise_a=0.0),
        joints=JointRangeParams(random_zero=False),
    )
    return Plant(params)
