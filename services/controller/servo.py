"""The joint servo level (§3.7): a fixed-rate loop and the per-joint phase-plane controller.

Each cycle reads the three encoders, forms per joint the error e = target − position
and its change per period δe (from the change of position, so that a new target
does not look like a velocity), looks the drive up in the joint's table (luts.py)
and writes the three DACs.  The loop keeps to a fixed rate on `loop.time()`
deadlines (k·period from the start, so it does not drift), or runs unthrottled in
simulated time (cycles × period) for lock-step tests against the plant.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.g64.registers import DAC_ZERO
from services.controller.luts import TableStack

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

DAC_SPAN = 127
"""Full drive in DAC steps either side of DAC_ZERO."""
ZERO_DACS: tuple[int, int, int] = (DAC_ZERO, DAC_ZERO, DAC_ZERO)
LEARN_BANDS = 4.0
"""The integral term learns within this many proportional bands of the target."""
STALL_CPP = 1.0
"""...and only while the joint moves less than this many counts per period (held up)."""


def drive_to_dacs(drive: FloatArray, dac_sign: FloatArray) -> tuple[int, int, int]:
    """Drives in [-1, 1] (shape (3,)) → offset-binary DAC bytes."""
    raw = np.rint(DAC_ZERO + np.clip(drive, -1.0, 1.0) * dac_sign * DAC_SPAN).astype(np.int64)
    return (int(raw[0]), int(raw[1]), int(raw[2]))


def measured_rate_cpp(
    counts: IntArray, last_counts: IntArray | None, dt_s: float, period_s: float
) -> FloatArray:
    """Change of position per nominal period between two readings `dt_s` apart (the interval
    clamped to 0.5–2 periods, like §7.4's `TempTime`); zeros without a previous reading."""
    if last_counts is None:
        return np.zeros(3)
    scale = period_s / min(max(dt_s, 0.5 * period_s), 2.0 * period_s)
    rate: FloatArray = (counts - last_counts).astype(np.float64) * scale
    return rate


class CycleClock:
    """Fixed-rate cycle deadlines, throttled on the event loop or in simulated time.

    Throttled: cycle k is due at start + k·period on the monotonic timer
    (`loop.time()`); a late cycle skips the deadlines it missed (counted in
    `overruns`) instead of bunching up, and no error accumulates from cycle to cycle.
    Unthrottled: `tick()` only yields to the loop and time advances by one period
    per cycle, which is exactly the lock-step plant's notion of time.

    Args:
        period_s: the cycle period.
        throttled: keep to real time.
        history: how many measured cycle intervals to keep (for the jitter benchmark).
        timer: monotonic seconds; default the running loop's `time()`.
        sleep: waits so many seconds; default `asyncio.sleep`.
    """

    def __init__(
        self,
        period_s: float,
        throttled: bool = True,
        history: int = 4096,
        timer: Callable[[], float] | None = None,
        sleep: Callable[[float], Awaitable[None]] | None = None,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self.throttled = throttled
        self.cycles = 0
        self.overruns = 0
        self.intervals_s: deque[float] = deque(maxlen=history)
        self._timer = timer or (lambda: asyncio.get_running_loop().time())
        self._sleep = sleep or asyncio.sleep
        self._epoch_s = time.time()
        self._start: float | None = None
        self._last = 0.0
        self._k = 0

    def now(self) -> float:
        """Seconds since the Unix epoch, on this clock (simulated when unthrottled)."""
        if not self.throttled or self._start is None:
            return self._epoch_s + self.cycles * self.period_s
        return self._epoch_s + (self._timer() - self._start)

    def deadline(self) -> float:
        """When the current cycle was due, on the timer (throttled)."""
        return (self._start or 0.0) + self._k * self.period_s

    async def tick(self) -> float:
        """Wait for the next cycle; return the time since the previous one."""
        self.cycles += 1
        if not self.throttled:
            await asyncio.sleep(0)
            return self.period_s
        if self._start is None:
            self._start = self._last = self._timer()
            self._epoch_s = time.time()
            await asyncio.sleep(0)
            return self.period_s
        self._k += 1
        now = self._timer()
        late_s = now - self.deadline()
        if late_s > self.period_s:
            missed = math.floor(late_s / self.period_s)
            self.overruns += missed
            self._k += missed
        await self._sleep(max(0.0, self.deadline() - now))
        t = self._timer()
        dt = t - self._last
        self._last = t
        self.intervals_s.append(dt)
        return dt


@dataclass(frozen=True, slots=True)
class ServoOutput:
    """One cycle of the servo level.

    Args:
        dacs: the bytes written.
        drive: per joint drive in [-1, 1]. Shape (3,).
        error_counts: target − position. Shape (3,).
        de_cpp: change of error per period. Shape (3,).
    """

    dacs: tuple[int, int, int]
    drive: FloatArray
    error_counts: IntArray
    de_cpp: FloatArray


class JointServo:
    """Three phase-plane controllers read together from a table stack.

    Beyond the table (where we go further than 1990): a slow integral of the error
    within LEARN_BANDS proportional bands while the joint is held up
    (moving under STALL_CPP), clamped to `bias_max`, learns the drive that gravity
    and the load-dependent base friction need (they vary from 0.05 to 0.16 of full
    drive over the workspace in the sim, more than any fixed table can hold to the
    4-count goal tolerance).  It does not integrate in the dead band or far from the
    target, so it cannot wind up during a move.

    Args:
        dac_sign: per joint, +1 if positive drive moves the joint positive.
        period_s: the nominal cycle period the tables were built for.
        prop_band_counts: per joint, K of the table (the integrator's region).
        dead_band_counts: per joint, no integration within this error.
        ki_per_count_s: per joint, integral gain (drive per count-second).
        bias_max: per joint, clamp on the integral term.
    """

    def __init__(
        self,
        dac_sign: tuple[int, int, int],
        period_s: float,
        prop_band_counts: tuple[float, float, float],
        dead_band_counts: tuple[float, float, float],
        ki_per_count_s: tuple[float, float, float],
        bias_max: tuple[float, float, float],
    ) -> None:
        self._sign = np.asarray(dac_sign, dtype=np.float64)
        self._period_s = period_s
        self._learn_band = LEARN_BANDS * np.asarray(prop_band_counts, dtype=np.float64)
        self._dead = np.asarray(dead_band_counts, dtype=np.float64)
        self._ki = np.asarray(ki_per_count_s, dtype=np.float64)
        self._bias_max = np.asarray(bias_max, dtype=np.float64)
        self._last_counts: IntArray | None = None
        self.bias = np.zeros(3)

    def reset(self) -> None:
        """Forget the previous reading and the integral (after a stop or a gap in the readings)."""
        self._last_counts = None
        self.bias[:] = 0.0

    def rate_cpp(self, counts: IntArray, dt_s: float) -> FloatArray:
        """Change of position per nominal period, from the last reading; zeros on the first."""
        return measured_rate_cpp(counts, self._last_counts, dt_s, self._period_s)

    def step(
        self,
        counts: IntArray,
        target_counts: IntArray,
        direction: FloatArray,
        stack: TableStack,
        dt_s: float,
        drive_limit: float = 1.0,
    ) -> ServoOutput:
        """One control cycle.

        Args:
            counts: calibrated encoder counts. Shape (3,).
            target_counts: the demand. Shape (3,).
            direction: per joint ±1, the direction of the current move (tables are indexed in it).
            stack: the tables in force.
            dt_s: time since the previous reading.
            drive_limit: cap on |drive| for this move (slow approach).
        """
        de = -self.rate_cpp(counts, dt_s)
        self._last_counts = counts.copy()
        error = target_counts - counts
        ae = np.abs(error)
        learn = (ae <= self._learn_band) & (ae > self._dead) & (np.abs(de) < STALL_CPP)
        self.bias = np.clip(
            self.bias + np.where(learn, self._ki * error * dt_s, 0.0),
            -self._bias_max,
            self._bias_max,
        )
        drive = stack.lookup(error * direction, de * direction) * direction + self.bias
        drive = np.clip(drive, -drive_limit, drive_limit)
        return ServoOutput(drive_to_dacs(drive, self._sign), drive, error, de)
