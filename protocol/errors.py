"""Errors of the wire.  One root, so a daemon can catch everything the protocol raises.

WorkcellError
├── TransportError
│   ├── LinkTimeout        a bus wait ran past its deadline
│   └── LinkClosed         the link (session, port) is gone
├── DecodeError            bytes that are not a valid message (bad msgpack, schema, version, size)
├── FramingError           a serial frame that failed COBS or CRC
├── TransferError          a transfer dropped: lost, duplicated, reordered or corrupt chunk
└── RegisterError          a G64 address or value out of range, or a register access that failed
"""

from __future__ import annotations


class WorkcellError(Exception):
    """Root of every error the workcell protocol raises."""


class TransportError(WorkcellError):
    """A link failed."""


class LinkTimeout(TransportError):
    """A wait on the bus ran past its deadline."""

    def __init__(self, what: str, timeout_s: float) -> None:
        self.what = what
        self.timeout_s = timeout_s
        super().__init__(f"{what}: no answer within {timeout_s:g} s")


class LinkClosed(TransportError):
    """The link is closed or was lost."""

    def __init__(self, link: str) -> None:
        self.link = link
        super().__init__(f"link closed: {link}")


class DecodeError(WorkcellError):
    """Bytes that do not decode to a valid message."""


class FramingError(WorkcellError):
    """A serial frame failed its COBS decoding or its CRC."""


class TransferError(WorkcellError):
    """A transfer was dropped before completion; `reason` says why."""

    def __init__(self, transfer_id: int, reason: str) -> None:
        self.transfer_id = transfer_id
        self.reason = reason
        super().__init__(f"transfer {transfer_id} dropped: {reason}")


class RegisterError(WorkcellError):
    """A G64 register address or value is out of range, or an access failed."""
