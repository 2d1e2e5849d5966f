"""The controller's configuration printed as TOML (`--print-config`) and read back."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from services.cli import main
from services.controller.config import (
    ControllerConfig,
    IdleConfig,
    JointConfig,
    ServoConfig,
    config_toml,
    load_config,
    parse_config,
)


def test_a_printed_config_reads_back_equal(tmp_path: Path) -> None:
    joints = (JointConfig(dac_sign=-1), JointConfig(kp=0.02), JointConfig(max_speed_deg_s=60.0))
    cfg = ControllerConfig(
        servo=ServoConfig(rate_hz=50.0, coordinated=False, joints=joints),
        idle=IdleConfig(waist_deg=(-20.0, 40.0)),
    )
    printed = tmp_path / "printed.toml"
    printed.write_text(config_toml(cfg))
    assert load_config(printed) == cfg
    assert parse_config(tomllib.loads(config_toml(ControllerConfig()))) == ControllerConfig()


def test_print_config_needs_no_g64_and_applies_the_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[telemetry]\nstate_rate_hz = 10.0\n")
    assert main(["controller", "--config", str(path), "--no-idle", "--print-config"]) == 0
    printed = parse_config(tomllib.loads(capsys.readouterr().out))
    expected = load_config(path)
    assert printed == dataclasses.replace(
        expected, idle=dataclasses.replace(expected.idle, enabled=False)
    )


def test_without_print_config_g64_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["controller"])
    assert exit_info.value.code == 2
    assert "required: --g64" in capsys.readouterr().err
