"""Messages ⇄ bytes: msgpack maps `{"v": 1, "c": <code>, ...fields}` checked against dataclasses.

The schema is read from the dataclasses in `protocol.messages` (their type hints),
so a new message needs no codec change.  Encoding coerces at the boundary (numpy
scalars and arrays become plain ints, floats and arrays); decoding checks every
field's type, then its meaning (the `protocol.bounds.Bound` each field declares:
finite, in range, bounded length and depth), and rejects anything else with a
`DecodeError` that names the field.  Encoding checks types only, so a sender's bad
value is refused by the receivers (logged, counted) instead of raising in its send loop;
`check(msg)` runs the decoder's meaning check on a message in hand.
"""

from __future__ import annotations

import dataclasses
import numbers
import operator
import types
import typing
from collections.abc import Callable, Iterable
from typing import Any

import msgpack

from protocol import messages
from protocol.bounds import (
    BOUND_KEY,
    UNPACK_LIMITS,
    Blob,
    Bound,
    Each,
    Fixed,
    Num,
    Text,
    Tree,
    shown,
)
from protocol.bounds import MAX_PAYLOAD_BYTES as MAX_PAYLOAD_BYTES
from protocol.codes import Code
from protocol.errors import DecodeError
from protocol.messages import SCHEMA_VERSION, Message, MoveFlags

Convert = Callable[[Any, str], Any]
"""(value, field path) → converted value; raises TypeError/ValueError with the path."""


def _type_name(value: object) -> str:
    return type(value).__name__


def _int(value: Any, path: str) -> int:
    if isinstance(value, bool) or isinstance(value, float):
        raise TypeError(f"{path}: expected an integer, got {_type_name(value)}")
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{path}: expected an integer, got {_type_name(value)}") from None


def _float(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{path}: expected a number, got {_type_name(value)}")
    return float(value)


def _str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{path}: expected a string, got {_type_name(value)}")
    return value


def _bytes(value: Any, path: str) -> bytes:
    if not isinstance(value, (bytes, bytearray, memoryview)):
        raise TypeError(f"{path}: expected bytes, got {_type_name(value)}")
    return bytes(value)


def _bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        # numpy bools are not bool subclasses; accept them by value.
        if type(value).__name__ == "bool_":
            return bool(value)
        raise TypeError(f"{path}: expected a boolean, got {_type_name(value)}")
    return value


def _flags(value: Any, path: str) -> MoveFlags:
    number = _int(value, path)
    if not 0 <= number <= 0xFF:
        raise ValueError(f"{path}: move flags must fit a byte, got {number}")
    return MoveFlags(number)


def _sequence(value: Any, path: str) -> list[Any]:
    if isinstance(value, (str, bytes, bytearray, dict)) or not isinstance(value, Iterable):
        raise TypeError(f"{path}: expected an array, got {_type_name(value)}")
    return list(value)


def _tuple_of(items: tuple[Convert, ...]) -> Convert:
    def convert(value: Any, path: str) -> tuple[Any, ...]:
        seq = _sequence(value, path)
        if len(seq) != len(items):
            raise ValueError(f"{path}: expected {len(items)} items, got {len(seq)}")
        return tuple(c(v, f"{path}[{i}]") for i, (c, v) in enumerate(zip(items, seq, strict=True)))

    return convert


def _tuple_var(item: Convert) -> Convert:
    def convert(value: Any, path: str) -> tuple[Any, ...]:
        return tuple(item(v, f"{path}[{i}]") for i, v in enumerate(_sequence(value, path)))

    return convert


def _optional(inner: Convert) -> Convert:
    def convert(value: Any, path: str) -> Any:
        return None if value is None else inner(value, path)

    return convert


def _free_map(value: Any, path: str) -> dict[str, object]:
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise TypeError(f"{path}: expected a map with string keys, got {_type_name(value)}")
    return dict(value)


_SCALARS: dict[object, Convert] = {
    int: _int,
    float: _float,
    str: _str,
    bytes: _bytes,
    bool: _bool,
    MoveFlags: _flags,
}


def _converter(hint: Any) -> Convert:
    """Build the checker/coercer for one type hint of `protocol.messages`."""
    if hint in _SCALARS:
        return _SCALARS[hint]
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _tuple_var(_converter(args[0]))
        return _tuple_of(tuple(_converter(a) for a in args))
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return _optional(_converter(rest[0]))
    if origin is dict:
        return _free_map
    raise TypeError(f"no wire form for type {hint!r}")


def _bound_fits(hint: Any, b: Bound | None) -> bool:
    """Whether bound `b` has the shape of type hint `hint` (None: nothing to check)."""
    if hint in (bool, MoveFlags):  # the type is the whole meaning (flags: a byte, by type)
        return b is None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        (inner,) = (a for a in args if a is not type(None))
        return _bound_fits(inner, b)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return isinstance(b, Each) and _bound_fits(args[0], b.item)
    if origin is tuple:
        return (
            isinstance(b, Fixed)
            and len(b.items) == len(args)
            and all(_bound_fits(a, i) for a, i in zip(args, b.items, strict=True))
        )
    kinds: dict[object, type[Bound]] = {int: Num, float: Num, str: Text, bytes: Blob}
    if origin is dict:
        return isinstance(b, Tree)
    return hint in kinds and isinstance(b, kinds[hint])


@dataclasses.dataclass(frozen=True, slots=True)
class _Schema:
    cls: type[Message]
    fields: dict[str, Convert]
    bounds: dict[str, Bound]
    required: frozenset[str]


def _schemas() -> dict[Code, _Schema]:
    """Every message's converters and bounds; a field without a fitting bound is an error
    here, at import, so no message can reach a daemon unchecked."""
    found: dict[Code, _Schema] = {}
    for obj in vars(messages).values():
        if isinstance(obj, type) and issubclass(obj, Message) and dataclasses.is_dataclass(obj):
            hints = typing.get_type_hints(obj, vars(messages))
            fields = {f.name: _converter(hints[f.name]) for f in dataclasses.fields(obj)}
            bounds: dict[str, Bound] = {}
            for f in dataclasses.fields(obj):
                b = f.metadata.get(BOUND_KEY)
                if not _bound_fits(hints[f.name], b):
                    raise TypeError(f"{obj.__name__}.{f.name}: bound {b!r} does not fit its type")
                if b is not None:
                    bounds[f.name] = b
            required = frozenset(
                f.name
                for f in dataclasses.fields(obj)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            )
            found[obj.code] = _Schema(obj, fields, bounds, required)
    missing = set(Code) - set(found)
    if missing:
        raise RuntimeError(f"codes without a message class: {sorted(c.value for c in missing)}")
    return found


SCHEMAS: dict[Code, _Schema] = _schemas()
MESSAGE_TYPES: dict[Code, type[Message]] = {code: s.cls for code, s in SCHEMAS.items()}
"""The message class of every code."""


def _plain(value: Any) -> Any:
    """Coerced field values → what msgpack packs (tuples as arrays, flags as ints)."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, MoveFlags):
        return int(value)
    return value


def encode(msg: Message) -> bytes:
    """Encode one message.  Raises TypeError/ValueError for a field of the wrong type."""
    schema = SCHEMAS.get(getattr(type(msg), "code", None))  # type: ignore[arg-type]
    if schema is None or type(msg) is not schema.cls:
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    wire: dict[str, Any] = {"v": SCHEMA_VERSION, "c": schema.cls.code.value}
    for name, convert in schema.fields.items():
        wire[name] = _plain(convert(getattr(msg, name), f"{schema.cls.code.value}.{name}"))
    try:
        payload: bytes = msgpack.packb(wire, use_bin_type=True)
    except (TypeError, ValueError) as err:  # e.g. an unpackable object inside SimEvent.detail
        raise TypeError(f"{schema.cls.code.value}: cannot encode: {err}") from err
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"{schema.cls.code.value}: {len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    return payload


def unpack(payload: bytes, what: str = "") -> Any:
    """msgpack → plain values within `protocol.bounds.UNPACK_LIMITS` (no container or string
    longer than any field may hold, no extension types, msgpack's own nesting limit);
    DecodeError naming `what` otherwise."""
    try:
        return msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True, **UNPACK_LIMITS
        )
    except Exception as err:  # msgpack raises several unrelated types for bad input
        if "max_ext_len" in str(err):
            why = "an extension type (msgpack Timestamp, ExtType) is no protocol value"
        elif isinstance(err, msgpack.StackError):
            why = "nested deeper than msgpack's stack"
        else:
            why = f"{type(err).__name__}: {err}"
        prefix = f"{what}: " if what else ""
        raise DecodeError(f"{prefix}not msgpack (within limits): {why}") from None


def _check_fields(schema: _Schema, values: dict[str, Any]) -> None:
    """The meaning check: every present, non-nil field within its bound (ValueError)."""
    for name, b in schema.bounds.items():
        value = values.get(name)
        if value is not None:
            b.check(value, f"{schema.cls.code.value}.{name}")


def check(msg: Message) -> None:
    """Raise DecodeError if `msg` is outside its fields' bounds (what `decode` refuses).

    For senders and tests that want to know before sending; `encode` does not call it.
    """
    schema = SCHEMAS[type(msg).code]
    try:
        _check_fields(schema, {n: getattr(msg, n) for n in schema.fields})
    except (TypeError, ValueError) as err:
        raise DecodeError(str(err)) from None


def decode(payload: bytes, expected: Code | None = None) -> Message:
    """Decode and check one message.

    Args:
        payload: the bytes received.
        expected: the code the key-expression says this is; a mismatch is an error.

    Raises:
        DecodeError: bad msgpack, wrong version, unknown or unexpected code, missing,
            unknown or mistyped field, a field outside its bound (NaN, out of range,
            too long, too deep), or more than MAX_PAYLOAD_BYTES.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    wire = unpack(payload)
    if not isinstance(wire, dict):
        raise DecodeError(f"expected a msgpack map, got {_type_name(wire)}")
    version = wire.pop("v", None)
    if version != SCHEMA_VERSION:
        raise DecodeError(f"schema version {shown(version)}, this end speaks {SCHEMA_VERSION}")
    name = wire.pop("c", None)
    try:  # a str first: Enum's own error message reprs the whole value (deep: RecursionError)
        code = Code(name) if isinstance(name, str) else None
    except ValueError:
        code = None
    if code is None:
        raise DecodeError(f"unknown message code {shown(name)}")
    if expected is not None and code is not expected:
        raise DecodeError(f"message {code.value!r} where {expected.value!r} was expected")
    schema = SCHEMAS[code]
    unknown = set(wire) - set(schema.fields)
    if unknown:
        raise DecodeError(f"{code.value}: unknown field(s) {shown(sorted(map(str, unknown)))}")
    missing = schema.required - set(wire)
    if missing:
        raise DecodeError(f"{code.value}: missing field(s) {sorted(missing)}")
    try:
        values = {n: schema.fields[n](v, f"{code.value}.{n}") for n, v in wire.items()}
        _check_fields(schema, values)
    except (TypeError, ValueError) as err:
        raise DecodeError(str(err)) from None
    return schema.cls(**values)
