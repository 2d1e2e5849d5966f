"""examples/config/*.toml are `workcell <daemon> --print-config` of today's defaults.

Each file must read back to the defaults with its daemon's own loader and hold every key
(and the same comment) that `--print-config` prints now, so a changed default, a new key
or a renamed one fails here until the file is printed again.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

from services.controller import config as controller
from services.planner import config as planner
from services.vision import config as vision
from sim import scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "config"

DEFAULTS: dict[str, tuple[Callable[[], str], Callable[[Path], object], object]] = {
    "vision": (
        lambda: vision.config_toml(vision.VisionConfig()),
        vision.load_config,
        vision.VisionConfig(),
    ),
    "planner": (
        lambda: planner.config_toml(planner.PlannerConfig()),
        planner.load_config,
        planner.PlannerConfig(),
    ),
    "controller": (
        lambda: controller.config_toml(controller.ControllerConfig()),
        controller.load_config,
        controller.ControllerConfig(),
    ),
    "sim": (
        lambda: scenario.settings_toml(scenario.parse_scenario({})),
        scenario.load_scenario,
        scenario.parse_scenario({}),
    ),
}


def _comments(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("#")]


@pytest.mark.parametrize("name", sorted(DEFAULTS))
def test_the_example_is_the_printed_defaults(name: str) -> None:
    printed, load, default = DEFAULTS[name]
    path = EXAMPLES / f"{name}.toml"
    text, expected = path.read_text(), printed()
    again = f"print it again: workcell {name} --print-config > examples/config/{name}.toml"
    assert tomllib.loads(text) == tomllib.loads(expected), again
    assert _comments(text) == _comments(expected), again
    assert load(path) == default
