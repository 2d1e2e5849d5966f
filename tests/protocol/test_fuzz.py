"""A short run of bench/fuzz.py (2,000 inputs per decoder family): no crash, no hang, no
corrupt delivery, no missed transfer.  The full run (10⁶ per family) is in
bench/results/fuzz.md."""

from __future__ import annotations

import pytest

from bench.fuzz import FAMILIES

HANG_S = 5.0
"""Generous: the CI box is loaded; a real hang is caught by the watchdog at 20 × this."""


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_fuzz_family_finds_nothing(family: str) -> None:
    tally = FAMILIES[family](2000, 7, HANG_S)
    assert tally.inputs >= 2000 and tally.refused > 0
    assert dict(tally.crashes) == {}, tally.examples
    assert (tally.hangs, tally.corrupt, tally.missed) == (0, 0, 0), tally.examples
