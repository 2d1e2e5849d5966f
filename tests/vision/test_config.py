"""The vision TOML: defaults, overrides, and clear errors for bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.vision.config import DEFAULT_TEMPLATES, VisionConfig, load_config, parse_config


def test_defaults_and_file(tmp_path: Path) -> None:
    assert load_config(None) == VisionConfig()
    assert VisionConfig().recognition.templates_file == DEFAULT_TEMPLATES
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
def test_bad_config_names_the_fault(data: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_config(data)
