"""What a decoded message may mean: the bounds of every field, and the one check of them.

The codec checks types (an angle is a number); this module says which numbers make sense
(a finite angle inside the joint limits), so garbage that decodes — NaN, an angle of 1e300,
a DAC of 300, a rate of zero, a million samples, a map nested a thousand deep — is refused
at the wire, before any daemon's logic sees it (docs/ARCHITECTURE.md §6a).

Each message field declares its bound once, beside the field, in `protocol.messages`:

    rate_hz: float = field(metadata=bound(RATE_HZ))

and `protocol.codec.decode` checks every field of every message against it, raising
`DecodeError` with the field named (``motor-currents.rate_hz: 0.0 outside (0, 1e+06]``).
The transfer bodies (`protocol.transfer.decode_locus`) use the same bounds.  Encoding
checks types only: a sender's bug is refused (logged, counted) by its receivers rather
than raised inside the sender's own send loop.

Two kinds of configuration, deliberately different:

- `COMMANDED_DEG`: where the arm is asked to go (TASK, TASK-RESULT paths, trajectory loci):
  inside the joint limits of `cell.robot`, θ1 ∈ [−150, 150]°, θ2 ∈ [−30, 110]°,
  θ3 ∈ [90, 180]°.
- `READING_DEG`: what the controller read off its encoders (STATE, VIA-POINT, NEW-DEMAND,
  COLLISION, ROBOT-ENTERING/LEAVING): a servo overshoots a limit by a few counts, and until
  the limit-switch calibration the counters' zero is wherever they powered up (the first
  reading taken as a signed 16-bit count is up to ±410° away, plus the joint's travel), so
  a reading is only checked for plausibility: finite, within ±1000°.

Protocol imports `cell.robot` for the joint limits and `cell.grid` for the grid a BLOCKED
body claims: both are leaf modules (numpy only) that import nothing of protocol, so there
is no cycle, and the limits have one home (tests/protocol/test_bounds.py pins the rule).
"""

from __future__ import annotations

import abc
import math
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cell.robot import LOWER_DEG, UPPER_DEG

_SHOWN = reprlib.Repr()
_SHOWN.maxstring = _SHOWN.maxother = 40
_SHOWN.maxlevel = 3


def shown(value: object) -> str:
    """A short repr of untrusted input for an error message: cut, never recursing deep (a
    value nested 1,000 deep has no full repr within Python's recursion limit)."""
    return _SHOWN.repr(value)


BOUND_KEY = "bound"
"""The dataclass field metadata key a field's `Bound` is stored under."""


class Bound(abc.ABC):
    """A rule a decoded value must satisfy; `check` raises ValueError naming `path`."""

    __slots__ = ()

    @abc.abstractmethod
    def check(self, value: Any, path: str) -> None:
        """Raise ValueError (with `path` in the message) unless `value` is within the bound."""


@dataclass(frozen=True, slots=True)
class Num(Bound):
    """A finite number in [lo, hi]; `lo_open` / `hi_open` exclude that end.  NaN never fits."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    def check(self, value: Any, path: str) -> None:
        """Raise ValueError unless lo ≤ value ≤ hi (strictly, at an open end)."""
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        if not (above and below):  # NaN compares false both ways
            raise ValueError(f"{path}: {shown(value)} outside {self}")

    def __str__(self) -> str:
        lo, hi = (str(x) if isinstance(x, int) else f"{x:g}" for x in (self.lo, self.hi))
        return f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"


@dataclass(frozen=True, slots=True)
class Text(Bound):
    """A string of at most `max_len` characters, one of `choices` if given."""

    max_len: int
    choices: frozenset[str] | None = None

    def check(self, value: Any, path: str) -> None:
        """Raise ValueError if `value` is too long or not one of the choices."""
        if len(value) > self.max_len:
            raise ValueError(f"{path}: string of {len(value)} characters > {self.max_len}")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{path}: {shown(value)} is not one of {sorted(self.choices)}")


@dataclass(frozen=True, slots=True)
class Blob(Bound):
    """Bytes, at most `max_len` of them."""

    max_len: int

    def check(self, value: Any, path: str) -> None:
        """Raise ValueError if `value` is longer than `max_len`."""
        if len(value) > self.max_len:
            raise ValueError(f"{path}: {len(value)} bytes > {self.max_len}")


@dataclass(frozen=True, slots=True)
class Each(Bound):
    """A variable-length array (`tuple[X, ...]`) of at most `max_len` items, each within `item`
    (None: items need no check beyond their type, e.g. booleans)."""

    max_len: int
    item: Bound | None = None

    def check(self, value: Any, path: str) -> None:
        """Raise ValueError if the array is too long or an item is out of its bound."""
        if len(value) > self.max_len:
            raise ValueError(f"{path}: {len(value)} items > {self.max_len}")
        if self.item is not None:
            for i, v in enumerate(value):
                self.item.check(v, f"{path}[{i}]")


@dataclass(frozen=True, slots=True)
class Fixed(Bound):
    """A fixed-length array (`tuple[A, B, C]`): item i within `items[i]`."""

    items: tuple[Bound, ...]

    def check(self, value: Any, path: str) -> None:
        """Raise ValueError if an item is out of its bound."""
        for i, (b, v) in enumerate(zip(self.items, value, strict=True)):
            b.check(v, f"{path}[{i}]")


@dataclass(frozen=True, slots=True)
class Tree(Bound):
    """Free-form msgpack data (SIM-EVENT's `detail`): nil, booleans, integers, floats, strings,
    bytes, arrays and string-keyed maps, at most `max_depth` containers deep and `max_nodes`
    values in all, every string and key at most `max_text` characters.

    Checked iteratively (a map nested 1,000 deep is refused, not a RecursionError).  NaN is
    refused; ±inf is allowed here because an obstacle of unknown height has
    `height_mm = inf` (cell/obstacles.py) and the sim reports obstacles in `detail`.
    """

    max_depth: int
    max_nodes: int
    max_text: int

    def check(self, value: Any, path: str) -> None:
        """Raise ValueError at the first value that breaks a rule, naming its path."""
        todo: list[tuple[Any, str, int]] = [(value, path, 0)]
        nodes = 0
        while todo:
            v, where, depth = todo.pop()
            nodes += 1
            if nodes > self.max_nodes:
                raise ValueError(f"{path}: more than {self.max_nodes} values")
            if isinstance(v, Mapping | list | tuple):
                if depth >= self.max_depth:
                    raise ValueError(f"{where}: nested deeper than {self.max_depth}")
                if isinstance(v, Mapping):
                    for k, item in v.items():
                        if not isinstance(k, str) or len(k) > self.max_text:
                            raise ValueError(
                                f"{where}: a key must be a string of ≤ {self.max_text}"
                            )
                        todo.append((item, f"{where}.{k[:40]}", depth + 1))
                else:
                    todo.extend((item, f"{where}[{i}]", depth + 1) for i, item in enumerate(v))
            elif isinstance(v, str | bytes):
                if len(v) > self.max_text:
                    raise ValueError(f"{where}: {len(v)} characters > {self.max_text}")
            elif isinstance(v, float):
                if math.isnan(v):
                    raise ValueError(f"{where}: NaN")
            elif v is not None and not isinstance(v, int):  # bool is an int
                raise ValueError(f"{where}: {type(v).__name__} is not allowed here")


def bound(b: Bound) -> dict[str, Bound]:
    """Field metadata declaring `b`: `x: float = field(metadata=bound(TIME))`."""
    return {BOUND_KEY: b}


# ------------------------------------------------------------------------- sizes

ID_MAX = 2**63 - 1
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024
"""Largest message accepted: a 640×480 gray8 frame (300 KB) with room to spare."""
MAX_TRANSFER_BYTES = 64 * 1024 * 1024
"""Largest transfer body (a 0.5° bitmap with room to spare)."""
TEXT_MAX = 4096
"""Free text: reasons, errors (characters)."""
NAME_MAX = 64
"""Short names: modes, kinds, encodings, detectors, reasons from a fixed set."""
SAMPLES_MAX = 10_000
"""Motor-current rows per MOTOR-CURRENTS (the sim sends 50: 50 ms at 1 kHz)."""
VIA_MAX = 256
"""Via points of one TASK."""
PATH_MAX = 10_000
"""Configurations of one planned path (TASK-RESULT) or moves of one trajectory locus."""
G64_ITEMS_MAX = 64
"""Writes or reads of one G64 bus cycle (a servo cycle: 3 writes, 7 reads)."""
FRAME_SIDE_MAX = 8192
"""Pixels along either side of a camera frame."""
DETAIL_DEPTH_MAX = 8
DETAIL_NODES_MAX = 4096
DETAIL_TEXT_MAX = 1024

# msgpack's own limits while unpacking (`protocol.codec.unpack`): no container or string
# longer than any field may hold is even built, and no extension type (a msgpack Timestamp
# or ExtType has no place in any message) is accepted.
UNPACK_LIMITS: dict[str, int] = {
    "max_str_len": 4 * TEXT_MAX,  # UTF-8: at most 4 bytes a character
    "max_bin_len": MAX_PAYLOAD_BYTES,
    "max_array_len": max(SAMPLES_MAX, PATH_MAX, DETAIL_NODES_MAX),
    "max_map_len": DETAIL_NODES_MAX,
    "max_ext_len": 0,
}

# ------------------------------------------------------------------------- bounds

ID = Num(0, ID_MAX)
"""Transfer, request, task and path ids, sequence numbers, counters: non-negative."""
MOVE = Num(0, PATH_MAX)
"""A move number within a locus."""
JOINT = Num(0, 2)
"""0 base, 1 shoulder, 2 elbow."""
BYTE = Num(0, 0xFF)
"""A register byte, a DAC value."""
ADDRESS_MAX = (1 << 17) * 8 - 1
"""Highest G64 address (17 address lines on a 16-bit bus; &AFxxx fits comfortably)."""
ADDRESS = Num(0, ADDRESS_MAX)
TIME = Num(0.0, 1e10)
"""Seconds since the Unix epoch or the sender's start (1e10 s is the year 2286)."""
DURATION_S = Num(0.0, 1e6)
DURATION_MS = Num(0.0, 1e9)
RATE_HZ = Num(0.0, 1e6, lo_open=True)
"""A sampling rate: positive (a rate of zero divides by zero)."""
CURRENT_A = Num(-1000.0, 1000.0)
LIMIT_TOL_DEG = 1e-6
"""Float noise allowed on a joint limit."""
COMMANDED_DEG = Fixed(
    tuple(
        Num(lo - LIMIT_TOL_DEG, hi + LIMIT_TOL_DEG)
        for lo, hi in zip(LOWER_DEG, UPPER_DEG, strict=True)
    )
)
"""A configuration the arm is asked to reach: inside the joint limits."""
READING_DEG = Fixed((Num(-1000.0, 1000.0),) * 3)
"""A configuration read off the encoders: plausible only (see the module docstring)."""
SPEED = Num(0.0, 1.0, lo_open=True)
"""A move's speed scale (0, 1]."""
GAIN = Num(0.0, 10.0, lo_open=True)
CREEP = Num(0.0, 1.0, hi_open=True)
"""Preset drive at zero error, a fraction of full drive in [0, 1)."""
REPEAT = Num(1, 1000)
APPROACH_MM = Num(0.0, 1000.0)
FRAME_SIDE = Num(1, FRAME_SIDE_MAX)
TEXT = Text(TEXT_MAX)
NAME = Text(NAME_MAX)
DATA = Blob(MAX_PAYLOAD_BYTES)
DETAIL = Tree(DETAIL_DEPTH_MAX, DETAIL_NODES_MAX, DETAIL_TEXT_MAX)
CURRENTS = Each(SAMPLES_MAX, Fixed((CURRENT_A,) * 3))
G64_WRITES = Each(G64_ITEMS_MAX, Fixed((ADDRESS, BYTE)))
G64_READS = Each(G64_ITEMS_MAX, ADDRESS)
G64_DATA = Blob(G64_ITEMS_MAX)
DACS = Fixed((BYTE,) * 3)
DAC_ROWS = Each(SAMPLES_MAX, DACS)
"""The drive at each current sample (MOTOR-CURRENTS.dacs)."""
