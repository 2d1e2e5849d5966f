"""Key-expressions `workcell/<cell>/<from>/<to>/<message>`, built and parsed here only."""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.codes import PARTIES, Code
from protocol.errors import DecodeError

ROOT = "workcell"
DEFAULT_CELL = "rm501"
ANY = "*"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-]+$")


def _check_chunk(what: str, value: str) -> None:
    if value != ANY and not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} is not a valid key chunk (letters, digits, _ and -)")


@dataclass(frozen=True, slots=True)
class Key:
    """One parsed key-expression."""

    cell: str
    sender: str
    recipient: str
    code: Code

    def __str__(self) -> str:
        return key(self.cell, self.sender, self.recipient, self.code)


def key(cell: str, sender: str, recipient: str, code: Code | str) -> str:
    """Build `workcell/<cell>/<from>/<to>/<message>`; `*` is allowed in any part (subscriptions)."""
    name = code.value if isinstance(code, Code) else code
    for what, value in (
        ("cell", cell),
        ("sender", sender),
        ("recipient", recipient),
        ("message", name),
    ):
        _check_chunk(what, value)
    return f"{ROOT}/{cell}/{sender}/{recipient}/{name}"


def addressed_to(cell: str, recipient: str) -> str:
    """Everything addressed to one party of one cell."""
    return f"{ROOT}/{cell}/*/{recipient}/*"


def everything(cell: str | None = None) -> str:
    """All traffic of one cell, or of every cell."""
    return f"{ROOT}/{cell}/**" if cell else f"{ROOT}/**"


def parse(keyexpr: str) -> Key:
    """Parse a concrete key; raises DecodeError for anything that is not a workcell key."""
    parts = str(keyexpr).split("/")
    if len(parts) != 5 or parts[0] != ROOT:
        raise DecodeError(f"not a workcell key: {keyexpr!r}")
    _, cell, sender, recipient, name = parts
    if sender not in PARTIES or recipient not in PARTIES:
        raise DecodeError(f"unknown party in key {keyexpr!r}")
    try:
        code = Code(name)
    except ValueError:
        raise DecodeError(f"unknown message {name!r} in key {keyexpr!r}") from None
    return Key(cell, sender, recipient, code)


def alive(cell: str, party: str) -> str:
    """The liveliness token of one party: `workcell/<cell>/alive/<party>` (`*` allowed)."""
    for what, value in (("cell", cell), ("party", party)):
        _check_chunk(what, value)
    return f"{ROOT}/{cell}/alive/{party}"


def parse_alive(keyexpr: str) -> tuple[str, str]:
    """(cell, party) of a liveliness token key; DecodeError for anything else."""
    parts = str(keyexpr).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != "alive" or parts[3] not in PARTIES:
        raise DecodeError(f"not a workcell liveliness key: {keyexpr!r}")
    return parts[1], parts[3]
