"""The vision TOML: defaults, overrides, and clear errors for bad input."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import pytest

from services.vision.cli import main
from services.vision.config import (
    DEFAULT_TEMPLATES,
    VisionConfig,
    config_toml,
    load_config,
    parse_config,
)


def test_defaults_and_file(tmp_path: Path) -> None:
    assert load_config(None) == VisionConfig()
    assert VisionConfig().recognition.templates_path == DEFAULT_TEMPLATES
    path = tmp_path / "v.toml"
    path.write_text(
        '[camera]\nwidth_px = 640\nheight_px = 480\nreference_file = "empty.png"\n'
        '[recognition]\ntemplates_file = "mine.toml"\n[data]\nstep_deg = 2.5\nmethod = "slices"\n'
    )
    cfg = load_config(path)
    assert (cfg.camera.width_px, cfg.camera.height_px) == (640, 480)
    assert cfg.camera.reference_file == tmp_path / "empty.png"
    assert cfg.recognition.templates_file == tmp_path / "mine.toml"
    assert (cfg.data.step_deg, cfg.data.method) == (2.5, "slices")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"vision": {}}, "unknown tables"),
        ({"camera": {"fps": 30}}, r"\[vision.camera\] unknown key\(s\) 'fps'"),
        ({"camera": 3}, "must be a table"),
        ({"pipeline": {"median_ksize": 4}}, "odd"),
        ({"pipeline": {"threshold": 300}}, "threshold"),
        ({"recognition": {"unknown_error": 0}}, "unknown_error"),
        ({"events": {"debounce_frames": 0}}, "debounce_frames"),
        ({"events": {"move_limit_mm": 80}}, "move_limit_mm"),
        ({"data": {"method": "guess"}}, "method"),
        ({"camera": {"width_px": 4}}, "too small"),
        ({"pipeline": {"threshold": "high"}}, r"vision.pipeline.threshold must be int"),
    ],
)
def test_bad_config_names_the_fault(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_config(data)


def test_a_printed_config_reads_back_equal(tmp_path: Path) -> None:
    path = tmp_path / "v.toml"
    path.write_text(
        '[camera]\nurl = "dir:frames"\nreference_file = "empty.png"\nfolder_loop = true\n'
        '[recognition]\ntemplates_file = "mine.toml"\nunknown_error = 0.3\n'
        '[events]\nstate_stale_s = 0.25\n[data]\nmethod = "spheres"\n'
    )
    cfg = load_config(path)
    printed = tmp_path / "printed.toml"
    printed.write_text(config_toml(cfg))
    assert load_config(printed) == cfg
    assert parse_config(tomllib.loads(config_toml(VisionConfig()))) == VisionConfig()


def test_the_defaults_print_every_table_and_name_the_unset_paths() -> None:
    text = config_toml(VisionConfig())
    comment = " ".join(line[2:] for line in text.splitlines() if line.startswith("# "))
    assert "not written (TOML has no null): camera.reference_file, recognition.templates_file." in (
        comment
    )
    assert set(tomllib.loads(text)) == {"camera", "pipeline", "recognition", "events", "data"}


def test_print_config_merges_the_file_and_the_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "v.toml"
    path.write_text("[pipeline]\nthreshold = 100\n")
    argv = ["vision", "--print-config", "--config", str(path), "--width", "320", "--camera", "0"]
    assert main(argv) == 0
    printed = parse_config(tomllib.loads(capsys.readouterr().out))
    expected = load_config(path)
    camera = dataclasses.replace(expected.camera, width_px=320, url="0")
    assert printed == dataclasses.replace(expected, camera=camera)
