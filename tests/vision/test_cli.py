"""`workcell detect` and `workcell vision learn` on images the sim renders."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from cell.obstacles import Box, Cylinder
from services.vision.cli import main
from services.vision.config import DEFAULT_TEMPLATES
from services.vision.templates import load_templates
from sim.camera import Camera
from tests.vision.helpers import REPO, save_png

CAN = Cylinder(centre_mm=(-40.0, 300.0), diameter_mm=60.0, height_mm=140.0, name="beer can upright")
BOX = Box(centre_mm=(120.0, 360.0), size_mm=(110.0, 55.0, 35.0), name="matchbox flat")


@pytest.fixture
def images(tmp_path: Path, camera: Camera) -> tuple[Path, Path]:
    scene = save_png(tmp_path / "scene.png", camera.render([CAN, BOX]))
    empty = save_png(tmp_path / "empty.png", camera.render([]))
    return scene, empty


def test_detect_json(images: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    scene, empty = images
    assert main(["detect", str(scene), "--json", "--reference", str(empty)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["time_ms"] > 0
    by_name = {o["name"]: o for o in out["objects"]}
    assert set(by_name) == {CAN.name, BOX.name}
    for truth in (CAN, BOX):
        o = by_name[truth.name]
        assert math.dist(o["centre_mm"], truth.centre_mm) < 5.0
        assert 0.0 <= o["error"] < 0.2
        assert set(o["features"]) == {
            "area_mm2",
            "perimeter_mm",
            "diameter_mm",
            "compactness",
            "thinness_per_mm",
        }
    assert by_name[CAN.name]["model"]["type"] == "Cylinder"
    assert by_name[BOX.name]["model"]["size_mm"] == [110.0, 55.0, 35.0]


def test_detect_text_without_reference(images: tuple[Path, Path], capsys) -> None:
    assert main(["detect", str(images[0])]) == 0
    out = capsys.readouterr().out
    assert "beer can upright at X = -40" in out and "2 object(s)" in out


def test_unknown_objects_have_null_height_in_json(tmp_path: Path, camera: Camera, capsys) -> None:
    plate = Cylinder(centre_mm=(0.0, 300.0), diameter_mm=130.0, height_mm=10.0)
    path = save_png(tmp_path / "plate.png", camera.render([plate]))
    assert main(["detect", str(path), "--json"]) == 0
    (obj,) = json.loads(capsys.readouterr().out)["objects"]
    assert obj["name"] == "unknown" and obj["model"]["height_mm"] is None


def test_detect_masks_the_arm_given_its_pose(tmp_path: Path, camera: Camera, capsys) -> None:
    pose = (140.0, 20.0, 140.0)  # over the left of the field, clear of the can and the box
    scene = save_png(tmp_path / "arm.png", camera.render([CAN, BOX], q_deg=pose))
    empty = save_png(tmp_path / "empty.png", camera.render([]))
    assert main(["detect", str(scene), "--json", "--reference", str(empty)]) == 0
    unmasked = json.loads(capsys.readouterr().out)["objects"]
    assert len(unmasked) > 2 or any(o["name"] == "unknown" for o in unmasked)  # the arm shows
    args = ["detect", str(scene), "--json", "--reference", str(empty)]
    assert main([*args, "--pose", ",".join(map(str, pose))]) == 0
    masked = json.loads(capsys.readouterr().out)["objects"]
    assert {o["name"] for o in masked} == {CAN.name, BOX.name}
    assert main(["detect", str(scene), "--pose", "60,20"]) == 2
    assert "--pose must be three angles" in capsys.readouterr().err


def test_detect_unreadable_image_is_a_clear_error(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    assert main(["detect", str(bad)]) == 2
    assert "not a readable image" in capsys.readouterr().err
    assert main(["detect", str(tmp_path / "missing.png")]) == 2


def test_learn_appends_a_template_that_then_recognises(
    tmp_path: Path, camera: Camera, capsys
) -> None:
    templates = tmp_path / "templates.toml"
    templates.write_text(DEFAULT_TEMPLATES.read_text())
    tin = Cylinder(centre_mm=(30.0, 330.0), diameter_mm=100.0, height_mm=40.0)
    path = save_png(tmp_path / "tin.png", camera.render([tin]))
    empty = save_png(tmp_path / "empty.png", camera.render([]))
    common = ["--templates", str(templates), "--reference", str(empty)]
    assert main(["detect", str(path), "--json", *common]) == 0
    assert json.loads(capsys.readouterr().out)["objects"][0]["name"] == "unknown"
    argv = ["vision", "learn", "biscuit tin", "--image", str(path), "--height-mm", "40", *common]
    assert main(argv) == 0
    learned = {t.name: t for t in load_templates(templates)}["biscuit tin"]
    assert learned.shape == "cylinder" and learned.height_mm == 40.0
    assert learned.diameter_mm == pytest.approx(100.0, abs=4.0)
    moved = Cylinder(centre_mm=(-100.0, 250.0), diameter_mm=100.0, height_mm=40.0)
    path2 = save_png(tmp_path / "tin2.png", camera.render([moved]))
    capsys.readouterr()
    assert main(["detect", str(path2), "--json", *common]) == 0
    (obj,) = json.loads(capsys.readouterr().out)["objects"]
    assert obj["name"] == "biscuit tin" and obj["model"]["height_mm"] == 40.0
    # Learning the same name twice, or with two objects in view, is refused.
    assert main(argv) == 2
    two = save_png(tmp_path / "two.png", camera.render([CAN, BOX]))
    assert main(["vision", "learn", "pair", "--image", str(two), *common]) == 1
    assert main(["vision", "learn", "box", "--shape", "box", "--image", str(path), *common]) == 2


def test_learn_from_a_camera_folder(tmp_path: Path, camera: Camera) -> None:
    templates = tmp_path / "t.toml"
    folder = tmp_path / "frames"
    folder.mkdir()
    save_png(folder / "0001.png", camera.render([BOX]))
    argv = ["vision", "learn", "brick", "--shape", "box", "--height-mm", "35"]
    assert main([*argv, "--camera", f"dir:{folder}", "--templates", str(templates)]) == 0
    (brick,) = load_templates(templates)
    assert brick.length_mm == pytest.approx(110.0, abs=4.0)
    assert brick.width_mm == pytest.approx(55.0, abs=4.0)


def test_console_script_detect(images: tuple[Path, Path]) -> None:
    workcell = Path(sys.executable).with_name("workcell")
    out = subprocess.run(
        [str(workcell), "detect", str(images[0]), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        check=True,
    )
    assert len(json.loads(out.stdout)["objects"]) == 2


def test_daemon_refuses_bad_setup_before_joining_the_bus(tmp_path: Path, capsys) -> None:
    assert main(["vision", "--templates", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"junk")
    assert main(["vision", "--reference", str(bad)]) == 2
    assert "not a readable image" in capsys.readouterr().err
    cfg = tmp_path / "v.toml"
    cfg.write_text("[camera]\nfps = 3\n")
    assert main(["vision", "--config", str(cfg)]) == 2
    assert "unknown key(s) 'fps'" in capsys.readouterr().err
