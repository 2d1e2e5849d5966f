"""The planner's configuration printed as TOML (`--print-config`) and read back."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from cell.robot import RobotModel
from services.cli import main
from services.planner.config import PlannerConfig, config_toml, load_config, parse_config
from services.planner.search import Metric


def test_a_printed_config_reads_back_equal(tmp_path: Path) -> None:
    cfg = PlannerConfig(
        step_deg=2.5,
        static_file=tmp_path / "static.toml",
        cache_dir=tmp_path / "cache",
        planner="local",
        metric=Metric.TIME,
        home_deg=(10.0, 5.0, 170.0),
        robot=RobotModel(upper_arm_radius_mm=70.0),
    )
    printed = tmp_path / "printed.toml"
    printed.write_text(config_toml(cfg))
    assert load_config(printed) == cfg
    assert parse_config(tomllib.loads(config_toml(PlannerConfig()))) == PlannerConfig()


def test_the_layout_is_the_planner_table_and_its_sections() -> None:
    document = tomllib.loads(config_toml(PlannerConfig()))
    assert set(document) == {"planner", "robot", "timing", "peaks", "adaption"}
    assert "bus" not in document["planner"] and document["planner"]["metric"] == "l1"


def test_print_config_merges_the_file_and_the_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "p.toml"
    path.write_text('[planner]\nmetric = "time"\n[peaks]\nlevel_a = 1.5\n')
    assert main(["planner", "--config", str(path), "--step", "10", "--print-config"]) == 0
    printed = parse_config(tomllib.loads(capsys.readouterr().out))
    assert printed == dataclasses.replace(load_config(path), step_deg=10.0)
