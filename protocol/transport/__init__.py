"""Transports chosen by URL; see `protocol.transport.base` for the interface.

zenoh                                          peer mode on loopback, no multicast scouting
zenoh:?mode=client&connect=tcp/127.0.0.1:7447  (connect/listen repeatable or comma-separated)
serial:///dev/ttyUSB0?baud=115200              (&arq=0: plain frames; &g64_deadline_ms=40)
/dev/ttyUSB0?baud=115200                       the same: a plain device path is a serial line
rfc2217://HOST:PORT, socket://HOST:PORT        any pyserial URL (loop://, spy://, hwgrep:// …),
                                               the same three options beside pyserial's own
memory://NAME                                  an in-process hub

Every serial form is opened by pyserial's `serial.serial_for_url`, so a URL handler pyserial
has (or one added to `serial.protocol_handler_packages`) is a serial line here too.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Collection, Sequence
from urllib.parse import parse_qs, unquote, urlsplit

import serial as pyserial  # the package attribute `serial` is our submodule

from protocol.credentials import Credentials
from protocol.transport.base import Sample, Transport, TransportStats

__all__ = [
    "SERIAL_OPTIONS",
    "Sample",
    "Transport",
    "TransportStats",
    "open_transport",
    "serial_port",
    "split_query",
]


SERIAL_OPTIONS = {"baud": "115200", "arq": "1", "g64_deadline_ms": "40"}
"""The serial link's own URL options and their defaults (PROTOCOL.md §5)."""


def _split_list(values: list[str]) -> list[str]:
    return [item for value in values for item in value.split(",") if item]


def split_query(url: str, names: Collection[str]) -> tuple[str, dict[str, str]]:
    """`url` without the query parameters in `names`, and their values (the last of each).

    The rest of the URL stays exactly as written: `urlunsplit` would turn `loop://` into
    `loop:` and drop pyserial's value-less flags (`rfc2217://h:p?ign_set_control`).
    """
    base, _, query = url.partition("?")
    kept: list[str] = []
    taken: dict[str, str] = {}
    for item in query.split("&") if query else ():
        key, _, value = item.partition("=")
        if unquote(key) in names:
            taken[unquote(key)] = unquote(value)
        elif item:
            kept.append(item)
    return (f"{base}?{'&'.join(kept)}" if kept else base), taken


def _pyserial_scheme(scheme: str) -> bool:
    """Whether pyserial's `serial_for_url` has a URL handler for `scheme` (its own lookup)."""
    if not re.fullmatch(r"[a-z][a-z0-9_]*", scheme):
        return False
    for package in pyserial.protocol_handler_packages:
        try:
            if importlib.util.find_spec(f"{package}.protocol_{scheme}") is not None:
                return True
        except ImportError:  # a handler package that is not installed
            continue
    return False


def serial_port(url: str) -> str | None:
    """The port `serial.serial_for_url` opens for a serial link URL; None: not a serial URL.

    `serial://PATH` and a plain device path (`/dev/ttyUSB0`) give the path; any URL pyserial
    has a handler for (`rfc2217://`, `socket://`, `loop://`, `spy://` …) gives itself, with
    its own query options and without this link's (`SERIAL_OPTIONS`).

    Raises:
        ValueError: `serial://` without a path, or an option a device path does not take.
    """
    port, _ = split_query(url, SERIAL_OPTIONS)
    scheme, has_scheme, rest = port.partition("://")
    device = has_scheme and scheme.lower() == "serial"
    if device or (not has_scheme and url.startswith("/")):
        path, _, extra = (rest if has_scheme else port).partition("?")
        if not path:
            raise ValueError(f"{url}: a serial URL needs a device path, e.g. serial:///dev/ttyUSB0")
        if extra:
            unknown = sorted({item.partition("=")[0] for item in extra.split("&")})
            raise ValueError(f"{url}: unknown serial parameter(s) {unknown}")
        return path
    return port if has_scheme and _pyserial_scheme(scheme.lower()) else None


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
        url: `zenoh[:?…]`, a serial line (`serial://PATH?baud=N`, a device path, or a
            pyserial URL: `serial_port`), or `memory://NAME`.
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
    port = serial_port(url)
    if port is not None:
        _, options = split_query(url, SERIAL_OPTIONS)
        numbers = {name: options.get(name, default) for name, default in SERIAL_OPTIONS.items()}
        for name, text in numbers.items():
            if not text.isdigit():
                raise ValueError(f"{url}: {name} must be an integer, got {text!r}")
        if numbers["arq"] not in ("0", "1"):
            raise ValueError(f"{url}: arq must be 0 or 1")
        from protocol.transport.serial import SerialTransport

        return SerialTransport(
            port,
            baud=int(numbers["baud"]),
            arq=numbers["arq"] == "1",
            g64_deadline_s=int(numbers["g64_deadline_ms"]) / 1000,
        )
    if scheme == "memory":
        from protocol.transport.memory import MemoryTransport

        return MemoryTransport(parts.netloc or "default")
    raise ValueError(
        f"unknown transport URL {url!r}; use zenoh[:?…], serial://PATH, a device path, "
        "a pyserial URL (rfc2217://, socket://, loop:// …) or memory://NAME"
    )
