"""Hypothesis strategies for every protocol message, derived from the dataclasses.

`message_of` / `any_message`: valid messages, each field drawn inside the bound it declares
(`protocol.bounds`), so they round-trip.  `wild_message_of` / `any_wild_message`: values of
the right type only — NaN, ±inf, negative ids, huge numbers, long strings — which `decode`
must either accept (when they happen to be in bounds) or refuse with a `DecodeError`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from hypothesis import strategies as st

from protocol import messages
from protocol.bounds import BOUND_KEY, Blob, Bound, Each, Fixed, Num, Text, Tree
from protocol.codec import MESSAGE_TYPES
from protocol.messages import Message, MoveFlags

_WILD: dict[object, st.SearchStrategy[Any]] = {
    int: st.integers(-(2**63), 2**63 - 1),
    float: st.floats(),  # NaN and ±inf included
    str: st.text(max_size=20),
    bytes: st.binary(max_size=64),
    bool: st.booleans(),
    MoveFlags: st.integers(0, 255).map(MoveFlags),
}

_json_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=False)
    | st.text(max_size=8)
)
_detail = st.dictionaries(
    st.text(max_size=8),
    st.recursive(
        _json_leaf,
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner),
        max_leaves=8,
    ),
    max_size=4,
)


def _number(hint: Any, b: Num) -> st.SearchStrategy[Any]:
    if hint is int:
        lo = math.floor(b.lo) + 1 if b.lo_open else math.ceil(b.lo)
        hi = math.ceil(b.hi) - 1 if b.hi_open else math.floor(b.hi)
        return st.integers(lo, hi)
    return st.floats(b.lo, b.hi, exclude_min=b.lo_open, exclude_max=b.hi_open)


def for_bound(hint: Any, b: Bound | None) -> st.SearchStrategy[Any]:
    """Valid values of a field typed `hint` with bound `b`."""
    if hint in (bool, MoveFlags):
        return _WILD[hint]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        (inner,) = (a for a in args if a is not type(None))
        return st.none() | for_bound(inner, b)
    if isinstance(b, Num):
        return _number(hint, b)
    if isinstance(b, Text):
        if b.choices is not None:
            return st.sampled_from(sorted(b.choices))
        return st.text(max_size=min(b.max_len, 20))
    if isinstance(b, Blob):
        return st.binary(max_size=min(b.max_len, 64))
    if isinstance(b, Each):
        return st.lists(for_bound(args[0], b.item), max_size=min(b.max_len, 5)).map(tuple)
    if isinstance(b, Fixed):
        return st.tuples(*(for_bound(a, i) for a, i in zip(args, b.items, strict=True)))
    if isinstance(b, Tree):
        return _detail
    raise TypeError(f"no strategy for {hint!r} with {b!r}")


def for_hint(hint: Any) -> st.SearchStrategy[Any]:
    """Any value of one message field type, in its bounds or not."""
    if hint in _WILD:
        return _WILD[hint]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(for_hint(args[0]), max_size=5).map(tuple)
        return st.tuples(*(for_hint(a) for a in args))
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*(st.none() if a is type(None) else for_hint(a) for a in args))
    if origin is dict:
        return _detail
    raise TypeError(hint)


def _fields(cls: type[Message]) -> list[tuple[dataclasses.Field[Any], Any]]:
    hints = typing.get_type_hints(cls, vars(messages))
    return [(f, hints[f.name]) for f in dataclasses.fields(cls)]  # type: ignore[arg-type]


def message_of(cls: type[Message]) -> st.SearchStrategy[Message]:
    """Valid instances of one message class (every field inside its bound)."""
    return st.builds(
        cls, **{f.name: for_bound(h, f.metadata.get(BOUND_KEY)) for f, h in _fields(cls)}
    )


def wild_message_of(cls: type[Message]) -> st.SearchStrategy[Message]:
    """Instances of one message class with any value of each field's type."""
    return st.builds(cls, **{f.name: for_hint(h) for f, h in _fields(cls)})


any_message: st.SearchStrategy[Message] = st.one_of(
    *(message_of(c) for c in MESSAGE_TYPES.values())
)
any_wild_message: st.SearchStrategy[Message] = st.one_of(
    *(wild_message_of(c) for c in MESSAGE_TYPES.values())
)
