"""Recognition by average error against templates (§5.5b) and the obstacle model it yields.

A template names a known obstacle in one orientation (the beer can upright, the same can
lying down, the matchbox flat or on end ...), its 3-D shape, and the five §5.5 parameters
it shows the overhead camera.  The parameters are computed from the shape's dimensions
unless the TOML gives them (templates learned from a camera carry measured values).

    parameter error = (object − template) / template
    average error   = mean |parameter error| over the five parameters

The template with the lowest average error wins; above `unknown_error` (20 %) for every
template the object is unknown and is modelled by its minimum bounding cylinder with an
infinite height (§5.3d, §5.5), which is always a safe model whatever recognition says.
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from cell.obstacles import Box, Cylinder, Obstacle
from services.vision.pipeline import FEATURE_NAMES, Features, Region

log = logging.getLogger(__name__)

SHAPES = ("cylinder", "lying-cylinder", "box")
"""cylinder: upright (diameter, height); lying-cylinder: on its side (diameter, length);
box: length × width footprint (length ≥ width) and a height."""

UNKNOWN = "unknown"


@dataclass(frozen=True, slots=True)
class Template:
    """One known obstacle in one orientation.

    Args:
        name: what `detect` reports, unique in a template file.
        shape: one of SHAPES.
        diameter_mm: cylinders.
        height_mm: vertical extent (cylinder, box); inf = unknown.
        length_mm: lying cylinder along its axis; box footprint's long side.
        width_mm: box footprint's short side.
        features: what the camera sees; None = computed from the dimensions.
    """

    name: str
    shape: str
    diameter_mm: float = 0.0
    height_mm: float = 0.0
    length_mm: float = 0.0
    width_mm: float = 0.0
    features: Features | None = None

    def __post_init__(self) -> None:
        if not self.name or self.name == UNKNOWN:
            raise ValueError(f"template name {self.name!r} is reserved or empty")
        if self.shape not in SHAPES:
            raise ValueError(
                f"template {self.name!r}: shape must be one of {SHAPES}, got {self.shape!r}"
            )
        needed = {
            "cylinder": ("diameter_mm", "height_mm"),
            "lying-cylinder": ("diameter_mm", "length_mm"),
            "box": ("length_mm", "width_mm", "height_mm"),
        }[self.shape]
        for name in needed:
            if not getattr(self, name) > 0:
                raise ValueError(f"template {self.name!r} ({self.shape}) needs {name} > 0")
        if self.shape == "box" and self.width_mm > self.length_mm:
            raise ValueError(f"template {self.name!r}: width_mm must not exceed length_mm")

    def expected(self) -> Features:
        """The parameters the camera should measure: given, or from the footprint."""
        if self.features is not None:
            return self.features
        if self.shape == "cylinder":
            d = self.diameter_mm
            return Features.from_measures(math.pi * d * d / 4.0, math.pi * d, d)
        short = self.diameter_mm if self.shape == "lying-cylinder" else self.width_mm
        a, b = self.length_mm, short
        return Features.from_measures(a * b, 2.0 * (a + b), math.hypot(a, b))

    def to_toml(self) -> str:
        """The template as a TOML `[[template]]` table (what `vision learn` appends)."""
        lines = ["[[template]]", f'name = "{self.name}"', f'shape = "{self.shape}"']
        for key in ("diameter_mm", "height_mm", "length_mm", "width_mm"):
            value = getattr(self, key)
            if value:
                lines.append(f"{key} = {_toml_float(value)}")
        if self.features is not None:
            lines.append("[template.features]")
            lines += [f"{k} = {_toml_float(v)}" for k, v in self.features.as_dict().items()]
        return "\n".join(lines) + "\n"


def _toml_float(value: float) -> str:
    return "inf" if math.isinf(value) else f"{value:.6g}"


def parse_templates(data: dict[str, Any]) -> list[Template]:
    """Templates from a TOML table `{"template": [...]}`.

    Raises:
        ValueError: naming the template and the field on bad input, or a duplicate name.
    """
    tables = data.get("template", [])
    if not isinstance(tables, list):
        raise ValueError("templates: `template` must be an array of tables ([[template]])")
    known = {"name", "shape", "diameter_mm", "height_mm", "length_mm", "width_mm", "features"}
    out: list[Template] = []
    for i, table in enumerate(tables):
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"template #{i + 1}: unknown keys {unknown}")
        values = dict(table)
        feats = values.pop("features", None)
        if feats is not None:
            if set(feats) != set(FEATURE_NAMES):
                raise ValueError(f"template #{i + 1}: features need exactly {list(FEATURE_NAMES)}")
            values["features"] = Features(**{k: float(v) for k, v in feats.items()})
        try:
            out.append(Template(**values))
        except TypeError as err:
            raise ValueError(f"template #{i + 1}: {err}") from err
    names = [t.name for t in out]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"templates: duplicate names {dupes}")
    return out


def load_templates(path: Path) -> list[Template]:
    """Read a template file."""
    with open(path, "rb") as f:
        return parse_templates(tomllib.load(f))


def append_template(path: Path, template: Template) -> None:
    """Append one template to a file, refusing a name that is already there."""
    existing = load_templates(path) if path.exists() else []
    if any(t.name == template.name for t in existing):
        raise ValueError(f"{path} already has a template named {template.name!r}")
    with open(path, "a", encoding="utf-8") as f:
        f.write("\n" + template.to_toml())


@dataclass(frozen=True, slots=True)
class Match:
    """The recogniser's verdict on one region.

    Args:
        template: the best template, or None = unknown.
        error: average error to the best template (fraction, 0.11 = 11 %).
    """

    template: Template | None
    error: float

    @property
    def name(self) -> str:
        """The template's name, or "unknown"."""
        return self.template.name if self.template is not None else UNKNOWN


class Recogniser:
    """Average-error template matching (§5.5b), vectorised over all templates.

    Args:
        templates: the known obstacles.
        unknown_error: the 20 % limit.
        axis_tolerance_deg: see RecognitionConfig.
    """

    def __init__(
        self,
        templates: Sequence[Template],
        unknown_error: float = 0.20,
        axis_tolerance_deg: float = 10.0,
    ) -> None:
        self.templates = tuple(templates)
        self.unknown_error = unknown_error
        self.axis_tolerance_deg = axis_tolerance_deg
        self._table = np.array([t.expected().vector() for t in self.templates]).reshape(
            -1, len(FEATURE_NAMES)
        )

    def errors(self, features: Features) -> npt.NDArray[np.float64]:
        """Average error to every template. Shape (n_templates,)."""
        errors = np.abs(features.vector() - self._table) / self._table
        return np.asarray(errors.mean(axis=1), np.float64)

    def match(self, features: Features) -> Match:
        """The best template, or unknown when even the best is above the limit."""
        if not self.templates:
            return Match(None, math.inf)
        errors = self.errors(features)
        best = int(np.argmin(errors))
        error = float(errors[best])
        if error > self.unknown_error:
            return Match(None, error)
        return Match(self.templates[best], error)

    def classify(self, region: Region) -> tuple[Match, Obstacle]:
        """Match a region and model it; a match whose model does not hold the region is unknown.

        Average error alone can take a stranger for a template (a triangular prism is
        within 11 % of the matchbox on its side); the model must then still cover what
        the camera saw, or it could be unsafe.  So the region's outline (its pixel-square
        hull) must lie inside the template model's footprint, within the region's margin;
        if it does not, the object is unknown and gets the bounding cylinder.
        """
        match = self.match(region.features)
        model = self.model(region, match)
        if match.template is None or _holds(model, region):
            return match, model
        log.debug(  # per frame: DEBUG, or the console floods while an unknown object stays
            "%s matched at %.1f %% but its outline does not fit the region: unknown",
            match.name,
            100.0 * match.error,
        )
        unknown = Match(None, match.error)
        return unknown, self.model(region, unknown)

    def model(self, region: Region, match: Match) -> Obstacle:
        """The obstacle model for a region: the template's shape, or the bounding cylinder.

        Unknown: minimum enclosing circle of every pixel of the region, widened by the
        region's margin (what thresholding and filtering may have cut off), infinite height.
        Known: the template's dimensions at the measured centre, turned to the measured
        orientation (cv2.minAreaRect of the region).
        """
        t = match.template
        if t is None:
            x, y, r = region.circle_mm
            diameter = 2.0 * (r + region.margin_mm)
            return Cylinder(
                centre_mm=(x, y), diameter_mm=diameter, height_mm=math.inf, name=UNKNOWN
            )
        centre = region.centre_mm
        yaw = region.rect_mm[4]
        if t.shape == "cylinder":
            return Cylinder(
                centre_mm=centre, diameter_mm=t.diameter_mm, height_mm=t.height_mm, name=t.name
            )
        if t.shape == "lying-cylinder":
            axis = _axis_for(yaw, self.axis_tolerance_deg)
            if axis is not None:
                return Cylinder(
                    centre_mm=centre,
                    diameter_mm=t.diameter_mm,
                    height_mm=t.length_mm,
                    axis=axis,
                    name=t.name,
                )
            size = (t.length_mm, t.diameter_mm, t.diameter_mm)
        else:
            size = (t.length_mm, t.width_mm, t.height_mm)
        return Box(centre_mm=centre, size_mm=size, yaw_deg=yaw, name=t.name)


def _holds(model: Obstacle, region: Region) -> bool:
    """Whether every point of the region's hull lies inside the model's footprint (± margin)."""
    footprint = np.asarray(model.footprint_xy(64), dtype=np.float32).reshape(-1, 1, 2)
    depth_mm = np.array(
        [cv2.pointPolygonTest(footprint, (float(x), float(y)), True) for x, y in region.hull_mm]
    )
    return bool(np.all(depth_mm >= -region.margin_mm))


def _axis_for(yaw_deg: float, tolerance_deg: float) -> Literal["x", "y"] | None:
    """The axis ("x" or "y") when the long side lies within the tolerance of that axis."""
    if abs(yaw_deg) <= tolerance_deg:
        return "x"
    if abs(abs(yaw_deg) - 90.0) <= tolerance_deg:
        return "y"
    return None
