"""TOML tables → frozen configuration dataclasses, checked against their type hints.

The one reader behind every daemon's configuration (vision, planner, controller) and the
sim's plant parameters.  A table overrides the fields of a default instance; a nested
table overrides the nested default (so per-joint defaults that differ survive a partial
table), a list of tables overrides a tuple of dataclasses element by element.  Each
value is converted by its field's annotation — a number where a float is wanted (never a
bool), a list of the right length where a tuple is, a string where a `Path` (relative to
the file's folder) or an enum is — and an unknown key, a wrong type or a wrong length is
refused with the table and key named.  The dataclass's own `__post_init__` checks the
rest; its ValueError is re-raised with the table's name.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


def override(default: T, data: Any, where: str, base: Path | None = None) -> T:
    """`default` (a dataclass instance) with the fields named in the table `data` replaced.

    Args:
        where: the table's name for messages ("controller.servo", "plant").
        base: folder relative `Path` values are taken from (None: as written).

    Raises:
        ValueError: naming the table and key.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"[{where}] must be a table, got {type(data).__name__}")
    cls = type(default)
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(
            f"[{where}] unknown key(s) {', '.join(map(repr, unknown))}; "
            f"known: {', '.join(sorted(names))}"
        )
    changes = {
        key: _convert(hints[key], getattr(default, key), value, f"{where}.{key}", base)
        for key, value in data.items()
    }
    try:
        return dataclasses.replace(default, **changes)  # type: ignore[type-var]
    except (TypeError, ValueError) as err:
        raise ValueError(f"[{where}] {err}") from err


def _convert(hint: Any, current: Any, value: Any, where: str, base: Path | None) -> Any:
    """`value` as the annotation `hint` wants it (`current`: the default it replaces)."""
    origin = get_origin(hint)
    if hint is Any:
        return value
    if origin in (types.UnionType, typing.Union):
        options = [a for a in get_args(hint) if a is not type(None)]  # TOML has no null
        errors = []
        for option in options:
            try:
                return _convert(option, current, value, where, base)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError("; ".join(errors))
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        start = current if isinstance(current, hint) else hint()
        return override(start, value, where, base)
    if origin is tuple:
        return _tuple(get_args(hint), current, value, where, base)
    if origin is dict or hint is dict:
        if not isinstance(value, Mapping):
            raise ValueError(f"{where} must be a table, got {value!r}")
        return dict(value)
    if hint is Path:
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a path (a string), got {value!r}")
        path = Path(value)
        return path if base is None or path.is_absolute() else base / path
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            allowed = ", ".join(repr(m.value) for m in hint)
            raise ValueError(f"{where} must be one of {allowed}, got {value!r}") from None
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint in (int, bool, str):
        if type(value) is not hint:
            raise ValueError(f"{where} must be {hint.__name__}, got {value!r}")
        return value
    raise ValueError(f"{where}: no TOML form for {hint}")


def _tuple(args: tuple[Any, ...], current: Any, value: Any, where: str, base: Path | None) -> Any:
    """A tuple field: `tuple[X, ...]` (any length) or `tuple[X, Y, Z]` (that length)."""
    if not isinstance(value, list | tuple):
        raise ValueError(f"{where} must be a list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        hints = [args[0]] * len(value)
    elif len(value) != len(args):
        raise ValueError(f"{where} must be a list of {len(args)}, got {value!r}")
    else:
        hints = list(args)
    defaults = list(current) if isinstance(current, tuple) and len(current) == len(value) else []
    return tuple(
        _convert(h, defaults[i] if defaults else None, v, f"{where}[{i}]", base)
        for i, (h, v) in enumerate(zip(hints, value, strict=True))
    )
