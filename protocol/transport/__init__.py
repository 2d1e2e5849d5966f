"""Transports chosen by URL; see `protocol.transport.base` for the interface.

zenoh                                        peer mode on loopback, no multicast scouting
zenoh:?mode=client&connect=tcp/127.0.0.1:7447  (connect/listen repeatable or comma-separated)
serial:///dev/ttyUSB0?baud=115200             (&arq=0: plain frames; &g64_deadline_ms=40)
memory://NAME                                an in-process hub
"""

from __future__ import annotations

from collections.abc import Sequence
from urllib.parse import parse_qs, urlsplit

from protocol.credentials import Credentials
from protocol.transport.base import Sample, Transport, TransportStats

__all__ = ["Sample", "Transport", "TransportStats", "open_transport"]


def _split_list(values: list[str]) -> list[str]:
    return [item for value in values for item in value.split(",") if item]


def open_transport(
    url: str,
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    mode: str | None = None,
    credentials: Credentials | None = None,
    scout: bool = False,
    lease_s: float | None = None,
) -> Transport:
    """Build the transport a URL names (not yet opened: use `async with open_transport(url) as t`).

    Args:
        url: `zenoh[:?…]`, `serial://PATH?baud=N`, or `memory://NAME`.
        connect: extra zenoh endpoints to connect to (e.g. from `--connect`).
        listen: extra zenoh endpoints to listen on.
        mode: zenoh mode override ("peer", "client", "router").
        credentials: zenoh user/password (a router with access control wants them).
        scout: zenoh multicast scouting on the LAN (default off).
        lease_s: zenoh link lease (default zenoh's 10 s).

    The zenoh settings are ignored by the other transports: a serial line or an in-memory
    hub has no router to authenticate to.

    Raises:
        ValueError: an unknown scheme or a bad parameter.
    """
    parts = urlsplit(url)
    query = parse_qs(parts.query)
    scheme = parts.scheme or parts.path  # a bare "zenoh" parses as a path
    if scheme == "zenoh":
        unknown = set(query) - {"mode", "connect", "listen"}
        if unknown:
            raise ValueError(f"{url}: unknown zenoh parameter(s) {sorted(unknown)}")
        from protocol.transport.zenoh import ZenohTransport

        return ZenohTransport(
            mode=mode or query.get("mode", ["peer"])[-1],
            connect=[*_split_list(query.get("connect", [])), *connect],
            listen=[*_split_list(query.get("listen", [])), *listen],
            credentials=credentials,
            scout=scout,
            lease_s=lease_s,
        )
    if scheme == "serial":
        unknown = set(query) - {"baud", "arq", "g64_deadline_ms"}
        if unknown:
            raise ValueError(f"{url}: unknown serial parameter(s) {sorted(unknown)}")
        if not parts.path:
            raise ValueError(f"{url}: a serial URL needs a device path, e.g. serial:///dev/ttyUSB0")
        numbers = {"baud": "115200", "arq": "1", "g64_deadline_ms": "40"}
        for name, default in numbers.items():
            numbers[name] = text = query.get(name, [default])[-1]
            if not text.isdigit():
                raise ValueError(f"{url}: {name} must be an integer, got {text!r}")
        if numbers["arq"] not in ("0", "1"):
            raise ValueError(f"{url}: arq must be 0 or 1")
        from protocol.transport.serial import SerialTransport

        return SerialTransport(
            parts.path,
            baud=int(numbers["baud"]),
            arq=numbers["arq"] == "1",
            g64_deadline_s=int(numbers["g64_deadline_ms"]) / 1000,
        )
    if scheme == "memory":
        from protocol.transport.memory import MemoryTransport

        return MemoryTransport(parts.netloc or "default")
    raise ValueError(
        f"unknown transport URL {url!r}; use zenoh[:?…], serial://PATH or memory://NAME"
    )
