"""The public surface of `protocol`: sorted, complete, every name importable (httpx-style)."""

from __future__ import annotations

import protocol


def test_all_is_sorted_and_unique() -> None:
    assert protocol.__all__ == sorted(set(protocol.__all__))


def test_every_exported_name_exists_and_public_names_are_exported() -> None:
    for name in protocol.__all__:
        assert hasattr(protocol, name), name
    public = {
        name
        for name, value in vars(protocol).items()
        if not name.startswith("_") and getattr(value, "__module__", "").startswith("protocol.")
    }
    assert public - set(protocol.__all__) == set()


def test_every_message_class_is_exported() -> None:
    assert {cls.__name__ for cls in protocol.MESSAGE_TYPES.values()} <= set(protocol.__all__)
