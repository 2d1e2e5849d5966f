"""Readable one-line rendering of workcell traffic, for `workcell watch` and the zenoh-cli plugin.

    zenoh --connect tcp/127.0.0.1:7447 subscribe -k 'workcell/**' \
        --decoder workcell --line '{key} {value}'

prints e.g. ``workcell/rm501/planner/controller/stop stop {"reason": "collision"}``.
Registered in pyproject.toml under the entry-point group `zenoh_cli.codecs.decoders`.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from protocol.codec import decode as decode_message
from protocol.errors import DecodeError
from protocol.keys import parse
from protocol.messages import Message

SHOWN_BYTES = 16
"""Bytes fields longer than this are shown as their length and first bytes (frames are 300 KB)."""


def _plain(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        if len(value) <= SHOWN_BYTES:
            return value.hex()
        return f"<{len(value)} bytes {bytes(value[:SHOWN_BYTES]).hex()}…>"
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, int) and not isinstance(value, bool):
        return int(value)  # MoveFlags → its byte
    return value


def describe_message(msg: Message) -> str:
    """`<code> {json fields}` on one line."""
    fields = {f.name: _plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)}  # type: ignore[arg-type]
    return f"{msg.code.value} {json.dumps(fields, ensure_ascii=False)}"


def describe(key: object, payload: bytes) -> str:
    """One line for one sample; never raises (bad input is described, not hidden)."""
    try:
        code = parse(str(key)).code
    except DecodeError:
        code = None
    try:
        return describe_message(decode_message(payload, expected=code))
    except DecodeError as err:
        return f"<undecodable: {err}>"


def decode(key: object, value: bytes) -> str:
    """zenoh-cli decoder plugin entry point: `decode(key, value) -> str`."""
    return describe(key, value)
