"""The `workcell` dispatcher: version, help, and one line (not a traceback) for a bad invocation."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from services.cli import main, package_version
from tests.processes import ROOT


def run(*args: str) -> subprocess.CompletedProcess[str]:
    """`workcell ARGS` in a fresh interpreter (the commands configure logging)."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_version_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"workcell {package_version()}"
    assert main(["help"]) == 0
    assert "commands:" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["help", "plan"])
    assert exit_info.value.code == 0
    assert "usage: workcell plan" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["planner", "--link", "x"], "--link wants PARTY=URL"),
        (["planner", "--step", "7"], "does not divide the joint range"),
        (["planner", "--cell", "a/b"], "not a valid key chunk"),
        (["planner", "--transport", "bogus://x"], "unknown transport URL"),
        (["up", "--port", "99999"], "port must be 0-65535"),
        (["monitor", "--port", "99999"], "port must be 0-65535"),
    ],
)
def test_a_bad_invocation_is_one_line_not_a_traceback(args: list[str], says: str) -> None:
    done = run(*args)
    assert done.returncode in (1, 2)
    assert says in done.stderr
    assert "Traceback" not in done.stderr


def test_the_traceback_is_there_when_asked_for() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "planner", "--transport", "bogus://x"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "WORKCELL_TRACEBACK": "1"},
    )
    assert done.returncode == 1 and "Traceback" in done.stderr
