"""protocol.tomlconfig: TOML tables override configuration dataclasses, checked by type hint."""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from protocol.tomlconfig import as_table, dump_toml, override


class Colour(enum.StrEnum):
    RED = "red"
    BLUE = "blue"


@dataclass(frozen=True)
class Joint:
    gain: float = 1.0
    sign: int = 1


@dataclass(frozen=True)
class Config:
    rate_hz: float = 100.0
    count: int = 3
    on: bool = True
    name: str = "x"
    file: Path | None = None
    colour: Colour = Colour.RED
    angles: tuple[float, float, float] = (0.0, 0.0, 180.0)
    names: tuple[str, ...] = ()
    joints: tuple[Joint, Joint] = (Joint(), Joint(gain=2.0))
    inner: Joint = field(default_factory=lambda: Joint(sign=-1))
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")


def test_values_are_converted_by_their_hints(tmp_path: Path) -> None:
    cfg = override(
        Config(),
        {
            "rate_hz": 50,
            "file": "ref.png",
            "colour": "blue",
            "angles": [1, 2, 3],
            "names": ["a", "b"],
            "extra": {"k": 1},
        },
        "t",
        base=tmp_path,
    )
    assert cfg.rate_hz == 50.0 and isinstance(cfg.rate_hz, float)
    assert cfg.file == tmp_path / "ref.png" and cfg.colour is Colour.BLUE
    assert cfg.angles == (1.0, 2.0, 3.0) and cfg.names == ("a", "b") and cfg.extra == {"k": 1}
    assert override(Config(), {"file": "/abs/f"}, "t", base=tmp_path).file == Path("/abs/f")


def test_nested_tables_override_the_nested_defaults() -> None:
    cfg = override(Config(), {"joints": [{}, {"sign": -1}], "inner": {"gain": 3.0}}, "t")
    assert cfg.joints == (Joint(), Joint(gain=2.0, sign=-1))  # joint 2 keeps its gain of 2
    assert cfg.inner == Joint(gain=3.0, sign=-1)  # and the nested default its sign


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"rate": 1}, r"\[t\] unknown key\(s\) 'rate'; known: angles"),
        ({"rate_hz": "fast"}, "t.rate_hz must be a number"),
        ({"rate_hz": True}, "t.rate_hz must be a number"),
        ({"count": 2.5}, "t.count must be int"),
        ({"on": 1}, "t.on must be bool"),
        ({"angles": [1, 2]}, r"t.angles must be a list of 3"),
        ({"angles": 5}, "t.angles must be a list"),
        ({"colour": "green"}, "t.colour must be one of 'red', 'blue'"),
        ({"file": 3}, "t.file must be a path"),
        ({"joints": [{}, {"gain": "x"}]}, r"t.joints\[1\].gain must be a number"),
        ({"inner": 3}, r"\[t.inner\] must be a table"),
        ({"rate_hz": -1}, r"\[t\] rate_hz must be > 0"),
    ],
)
def test_bad_input_names_the_table_and_key(data: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        override(Config(), data, "t")


def _round_trip(cfg: Config, tmp_path: Path) -> Config:
    text = dump_toml(as_table(cfg), ["a test"])
    return override(Config(), tomllib.loads(text), "t", base=tmp_path)


def test_a_printed_table_reads_back_equal(tmp_path: Path) -> None:
    cfg = Config(
        rate_hz=math.inf,
        count=7,
        on=False,
        name='a "quoted" \\ name\n',
        file=tmp_path / "ref.png",
        colour=Colour.BLUE,
        angles=(1.0 / 3.0, -2.5e-7, 180.0),
        names=("x", "y = 1"),
        joints=(Joint(gain=0.1), Joint(sign=-1)),
        inner=Joint(gain=5.0),
        extra={"k": [1, 2], "nested": {"a": "b"}},
    )
    assert _round_trip(cfg, tmp_path) == cfg
    assert _round_trip(Config(), tmp_path) == Config()


def test_none_is_left_out_and_named_in_the_comment(tmp_path: Path) -> None:
    text = dump_toml(as_table(Config()), ["Made by a test."])
    assert text.startswith("# Made by a test.\n# Unset, so not written (TOML has no null): file.\n")
    assert "file" not in tomllib.loads(text)


def test_a_relative_path_is_written_absolute(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    table = as_table(Config(file=Path("ref.png")))
    assert table["file"] == str(tmp_path / "ref.png")


def test_excluded_fields_are_not_written() -> None:
    assert "inner" not in as_table(Config(), exclude={"inner"})
    with pytest.raises(TypeError, match="dataclass instance"):
        as_table(Config)
