"""Templates (§5.5b): parsing, average error, the 20 % limit and the models they give."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cell.obstacles import Box, Cylinder
from services.vision.config import DEFAULT_TEMPLATES
from services.vision.pipeline import Features, Region
from services.vision.templates import (
    UNKNOWN,
    Match,
    Recogniser,
    Template,
    append_template,
    load_templates,
    parse_templates,
)

CAN = Template("can", "cylinder", diameter_mm=60.0, height_mm=140.0)
BOX = Template("box", "box", length_mm=110.0, width_mm=55.0, height_mm=35.0)
LYING = Template("lying", "lying-cylinder", diameter_mm=60.0, length_mm=140.0)


def region(features: Features, centre=(10.0, 300.0), yaw_deg=0.0, radius_mm=31.0) -> Region:
    return Region(
        bbox_px=(0, 0, 1, 1),
        area_px=1,
        centre_mm=centre,
        features=features,
        hull_mm=np.zeros((3, 2)),
        circle_mm=(centre[0], centre[1], radius_mm),
        rect_mm=(centre[0], centre[1], 1.0, 1.0, yaw_deg),
    )


def test_expected_features_from_dimensions() -> None:
    f = CAN.expected()
    assert f.area_mm2 == pytest.approx(math.pi * 900)
    assert f.perimeter_mm == pytest.approx(60 * math.pi)
    assert f.compactness == pytest.approx(4 * math.pi)
    b = BOX.expected()
    assert (b.area_mm2, b.perimeter_mm) == (110 * 55, 330)
    assert b.diameter_mm == pytest.approx(math.hypot(110, 55))
    assert LYING.expected().area_mm2 == 140 * 60


def test_average_error_is_the_mean_relative_parameter_error() -> None:
    rec = Recogniser([CAN, BOX])
    t = CAN.expected()
    scaled = Features(
        t.area_mm2 * 1.1, t.perimeter_mm, t.diameter_mm, t.compactness, t.thinness_per_mm
    )
    assert rec.errors(scaled)[0] == pytest.approx(0.1 / 5)
    m = rec.match(scaled)
    assert m.template is CAN and m.name == "can" and m.error == pytest.approx(0.02)


def test_above_twenty_percent_is_unknown() -> None:
    rec = Recogniser([CAN], unknown_error=0.20)
    t = CAN.expected()
    far = Features.from_measures(t.area_mm2 * 3.0, t.perimeter_mm * 1.5, t.diameter_mm)
    m = rec.match(far)
    assert m.template is None and m.name == UNKNOWN and m.error > 0.20
    assert Recogniser([]).match(far).name == UNKNOWN


def test_unknown_model_is_the_bounding_cylinder_of_infinite_height() -> None:
    rec = Recogniser([CAN])
    model = rec.model(region(CAN.expected(), radius_mm=44.0), Match(None, 0.5))
    assert isinstance(model, Cylinder)
    assert model.diameter_mm == 88.0 and math.isinf(model.height_mm) and model.name == UNKNOWN


def test_known_models_take_the_template_shape_at_the_measured_pose() -> None:
    rec = Recogniser([CAN, BOX, LYING], axis_tolerance_deg=10.0)
    can = rec.model(region(CAN.expected()), Match(CAN, 0.01))
    assert can == Cylinder(centre_mm=(10.0, 300.0), diameter_mm=60.0, height_mm=140.0, name="can")
    box = rec.model(region(BOX.expected(), yaw_deg=25.0), Match(BOX, 0.01))
    assert isinstance(box, Box) and box.size_mm == (110.0, 55.0, 35.0) and box.yaw_deg == 25.0
    along_y = rec.model(region(LYING.expected(), yaw_deg=88.0), Match(LYING, 0.01))
    assert isinstance(along_y, Cylinder) and along_y.axis == "y" and along_y.height_mm == 140.0
    along_x = rec.model(region(LYING.expected(), yaw_deg=-4.0), Match(LYING, 0.01))
    assert isinstance(along_x, Cylinder) and along_x.axis == "x"
    slanted = rec.model(region(LYING.expected(), yaw_deg=45.0), Match(LYING, 0.01))
    assert isinstance(slanted, Box) and slanted.size_mm == (140.0, 60.0, 60.0)


def test_shipped_templates_are_told_apart() -> None:
    templates = load_templates(DEFAULT_TEMPLATES)
    rec = Recogniser(templates)
    for t in templates:
        errors = rec.errors(t.expected())
        assert rec.match(t.expected()).template is t
        assert np.sort(errors)[1] > 0.1, f"{t.name} is too close to another template"


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"template": [{"name": "a", "shape": "cone"}]}, "shape must be one of"),
        ({"template": [{"name": "a", "shape": "cylinder", "diameter_mm": 5}]}, "needs height_mm"),
        ({"template": [{"name": "a", "shape": "cylinder", "colour": 1}]}, "unknown keys"),
        ({"template": [{"name": "unknown", "shape": "cylinder"}]}, "reserved"),
        ({"template": {"name": "a"}}, "array of tables"),
        (
            {
                "template": [{"name": "a", "shape": "cylinder", "diameter_mm": 5, "height_mm": 1}]
                * 2
            },
            "duplicate",
        ),
        (
            {
                "template": [
                    {
                        "name": "a",
                        "shape": "cylinder",
                        "diameter_mm": 5,
                        "height_mm": 1,
                        "features": {},
                    }
                ]
            },
            "features need",
        ),
        (
            {
                "template": [
                    {"name": "a", "shape": "box", "length_mm": 1, "width_mm": 2, "height_mm": 1}
                ]
            },
            "width",
        ),
    ],
)
def test_bad_template_files_name_the_fault(table: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_templates(table)


def test_learned_templates_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "t.toml"
    path.write_text(DEFAULT_TEMPLATES.read_text())
    measured = Features.from_measures(1000.0, 130.0, 45.0)
    learned = Template("tin", "cylinder", diameter_mm=40.0, height_mm=math.inf, features=measured)
    append_template(path, learned)
    again = {t.name: t for t in load_templates(path)}
    assert again["tin"] == learned
    assert len(again) == len(load_templates(DEFAULT_TEMPLATES)) + 1
    with pytest.raises(ValueError, match="already has"):
        append_template(path, learned)


def test_a_match_whose_model_does_not_hold_the_outline_is_unknown() -> None:
    """Average error can take a stranger for a template; its model must still cover it."""
    rec = Recogniser([BOX])
    inside = np.array([[-50.0, 280.0], [50.0, 280.0], [50.0, 300.0], [-50.0, 300.0]])
    fits = dataclasses.replace(region(BOX.expected(), centre=(0.0, 290.0)), hull_mm=inside)
    match, model = rec.classify(fits)
    assert match.template is BOX and isinstance(model, Box)
    triangle = np.array([[-45.0, 260.0], [45.0, 260.0], [0.0, 338.0]])
    stranger = dataclasses.replace(fits, hull_mm=triangle, circle_mm=(0.0, 290.0, 52.0))
    match, model = rec.classify(stranger)
    assert match.template is None and match.error < 0.2  # it did match, but did not fit
    assert isinstance(model, Cylinder) and math.isinf(model.height_mm)
