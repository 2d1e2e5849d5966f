"""TOML tables ↔ frozen configuration dataclasses, checked against their type hints.

The one reader behind every daemon's configuration (vision, planner, controller) and the
sim's plant parameters, and the one writer of `--print-config` (`as_table`, `dump_toml`).
A table overrides the fields of a default instance; a nested table overrides the nested
default (so per-joint defaults that differ survive a partial table), a list of tables
overrides a tuple of dataclasses element by element.  Each value is converted by its
field's annotation — a number where a float is wanted (never a bool), a list of the
right length where a tuple is, a string where a `Path` (relative to the file's folder)
or an enum is — and an unknown key, a wrong type or a wrong length is refused with the
table and key named.  The dataclass's own `__post_init__` checks the rest; its
ValueError is re-raised with the table's name.

The writer is the reader's inverse: `as_table` turns an instance into the table
`override` reads back to an equal instance (a `Path` written absolute, so a printed file
means the same wherever it is moved; an enum as its value; a tuple as a list; a nested
dataclass as a table), and `dump_toml` writes it with tomli-w under a comment.  TOML has
no null, so a field that is None is left out of the file (its default, None, comes back)
and the comment names it.  tomli-w rather than a writer of our own: the small writer
that pairs with the standard library's tomllib, so the quoting and escaping of keys and
strings, the float forms (inf, nan, exact repr) and tables inside arrays are its tested
code, not ours.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import textwrap
import types
import typing
from collections.abc import Collection, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

import tomli_w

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


def as_table(obj: Any, exclude: Collection[str] = ()) -> dict[str, Any]:
    """The dataclass instance `obj` as the table `override` reads back to an equal instance.

    Every field that `__init__` takes, in declaration order, but those named in `exclude`
    (settings that come from elsewhere, e.g. a daemon's bus from its command line).  A
    field that is None stays None here: `dump_toml` leaves it out and names it.

    Raises:
        TypeError: a value with no TOML form.
    """
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise TypeError(f"as_table wants a dataclass instance, got {type(obj).__name__}")
    return {
        f.name: _plain(getattr(obj, f.name))
        for f in dataclasses.fields(obj)
        if f.init and f.name not in exclude
    }


def _plain(value: Any) -> Any:
    """One value as tomli-w writes it and `_convert` reads it back."""
    if value is None or isinstance(value, bool | int | float):
        return value
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, str):
        return value
    if isinstance(value, Path):
        return str(value.absolute())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return as_table(value)
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    raise TypeError(f"no TOML form for {type(value).__name__} {value!r}")


def add_print_config_argument(parser: argparse.ArgumentParser, read_back: str = "--config") -> None:
    """The daemons' `--print-config` flag: print the effective configuration as TOML, exit."""
    parser.add_argument(
        "--print-config",
        action="store_true",
        help=f"print the effective configuration as TOML (every key; {read_back} reads it "
        "back) and exit",
    )


def print_config_header(command: str, read_back: str = "--config FILE") -> list[str]:
    """The first comment lines of what `workcell COMMAND --print-config` prints."""
    return [
        f"The effective configuration of `workcell {command}`, every key with its value: the",
        f"built-in defaults merged with the file given ({read_back.split()[0]}) and with any",
        "command-line option that sets one of its keys.  Printed by",
        f"`workcell {command} --print-config`; read back unchanged by",
        f"`workcell {command} {read_back}`.",
    ]


def dump_toml(table: Mapping[str, Any], header: Sequence[str]) -> str:
    """`table` as a TOML document under `header` (comment lines), its None values left out.

    The comment ends by naming the keys left out ("Unset, so not written: …"), so a
    reader of the file knows they exist.

    Raises:
        TypeError: a value tomli-w cannot write (None inside an array among them).
    """
    unset = [".".join(path) for path in _none_paths(table, ())]
    lines = list(header)
    if unset:
        lines += textwrap.wrap(f"Unset, so not written (TOML has no null): {', '.join(unset)}.", 88)
    comment = "".join(f"# {line}".rstrip() + "\n" for line in lines)
    return f"{comment}\n{tomli_w.dumps(_without_none(table))}"


def _none_paths(table: Mapping[str, Any], where: tuple[str, ...]) -> Iterator[tuple[str, ...]]:
    """The dotted paths of the None values in `table` (in tables inside arrays too)."""
    for key, value in table.items():
        if value is None:
            yield (*where, key)
        elif isinstance(value, Mapping):
            yield from _none_paths(value, (*where, key))
        elif isinstance(value, list):
            for i, item in enumerate(value):
                if isinstance(item, Mapping):
                    yield from _none_paths(item, (*where, f"{key}[{i}]"))


def _without_none(value: Any) -> Any:
    """`value` with every None entry of its tables dropped."""
    if isinstance(value, Mapping):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_none(v) for v in value]
    return value
