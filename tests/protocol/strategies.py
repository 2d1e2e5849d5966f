"""Hypothesis strategies for every protocol message, derived from the dataclass type hints."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from hypothesis import strategies as st

from protocol import messages
from protocol.codec import MESSAGE_TYPES
from protocol.messages import Message, MoveFlags

_SCALARS: dict[object, st.SearchStrategy[Any]] = {
    int: st.integers(-(2**63), 2**63 - 1),
    float: st.floats(allow_nan=False),
    str: st.text(max_size=20),
    bytes: st.binary(max_size=64),
    bool: st.booleans(),
    MoveFlags: st.integers(0, 255).map(MoveFlags),
}


def for_hint(hint: Any) -> st.SearchStrategy[Any]:
    """A strategy for values of one message field type."""
    if hint in _SCALARS:
        return _SCALARS[hint]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(for_hint(args[0]), max_size=5).map(tuple)
        return st.tuples(*(for_hint(a) for a in args))
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*(st.none() if a is type(None) else for_hint(a) for a in args))
    if origin is dict:
        return st.dictionaries(
            st.text(max_size=8), st.integers(-100, 100) | st.text(max_size=8), max_size=4
        )
    raise TypeError(hint)


def message_of(cls: type[Message]) -> st.SearchStrategy[Message]:
    """A strategy for instances of one message class."""
    hints = typing.get_type_hints(cls, vars(messages))
    return st.builds(cls, **{f.name: for_hint(hints[f.name]) for f in dataclasses.fields(cls)})  # type: ignore[type-var]


any_message: st.SearchStrategy[Message] = st.one_of(
    *(message_of(c) for c in MESSAGE_TYPES.values())
)
