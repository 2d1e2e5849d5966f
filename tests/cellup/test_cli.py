"""Bad command lines get a clear error and a non-zero status, and start nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.cellup import bridge, cli, plot
from services.cellup.cli import scenario_tasks
from services.cellup.commands import DEFAULT_SCENARIO
from services.cellup.runner import default_scenario


def test_up_refuses_a_missing_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["up", "--scenario", str(tmp_path / "nope.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("zenoh", "must be a serial line"),
        ("memory://x", "must be a serial line"),
        ("/dev/ttyUSB0?speed=9600", "unknown serial parameter"),
    ],
)
def test_bridge_wants_a_serial_line(
    line: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert bridge.main(["bridge", "--serial", line, "--party", "vision"]) == 2
    assert message in capsys.readouterr().err


def test_plot_refuses_a_missing_scene(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert plot.main(["plot", "--scene", str(tmp_path / "nope.toml"), "--out", str(tmp_path)]) == 2
    assert "nope.toml" in capsys.readouterr().err


def test_the_default_scenario_is_the_demonstration_and_its_task_is_the_papers() -> None:
    path = default_scenario()
    assert path.name == DEFAULT_SCENARIO and path.exists()
    ((at_s, task),) = scenario_tasks(path)
    assert task.via_deg == ((30.0, 5.0, 100.0),) and task.goal_deg == (150.0, 5.0, 100.0)
    assert at_s >= 0
