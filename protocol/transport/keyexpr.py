"""Zenoh key-expression matching for the transports that have no router (memory, serial).

Supported: `*` (exactly one chunk) and `**` (zero or more chunks), the forms the
workcell uses.  Zenoh itself does the matching on the zenoh transport.
"""

from __future__ import annotations

from functools import lru_cache


def _match(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pattern:
        return not key
    head = pattern[0]
    if head == "**":
        return _match(pattern[1:], key) or (bool(key) and _match(pattern, key[1:]))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(pattern[1:], key[1:])


@lru_cache(maxsize=4096)
def matches(pattern: str, key: str) -> bool:
    """True if the concrete `key` matches the key-expression `pattern`."""
    return _match(tuple(pattern.split("/")), tuple(key.split("/")))
