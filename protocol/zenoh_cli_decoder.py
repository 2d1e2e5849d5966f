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
MAX_LINE_CHARS = 4096
"""A description longer than this is cut (a 10,000-sample MOTOR-CURRENTS would fill screens)."""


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


def _one_line(text: str) -> str:
    text = text.replace("\r", "\\r").replace("\n", "\\n")
    if len(text) <= MAX_LINE_CHARS:
        return text
    return f"{text[:MAX_LINE_CHARS]}… ({len(text)} characters)"


def describe(key: object, payload: bytes) -> str:
    """One line for one sample; never raises (bad input is described, not hidden).

    What the cell's receivers refuse — not msgpack, a msgpack Timestamp or other extension
    type, nesting past the bounds, a payload over `MAX_PAYLOAD_BYTES`, a field out of its
    bound — comes out as `<undecodable: why>`; anything else that goes wrong (a payload that
    is not bytes at all) as `<undescribable: why>`.
    """
    try:
        try:
            code = parse(str(key)).code
        except DecodeError:
            code = None
        try:
            return _one_line(describe_message(decode_message(bytes(payload), expected=code)))
        except DecodeError as err:
            return _one_line(f"<undecodable: {err}>")
    except Exception as err:  # a display plugin must never take its host down
        return _one_line(f"<undescribable: {type(err).__name__}: {err}>")


def decode(key: object, value: bytes) -> str:
    """zenoh-cli decoder plugin entry point: `decode(key, value) -> str`."""
    return describe(key, value)
