"""compose.yaml says what the argv builder of `workcell up` says, and docker-compose accepts it."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from services.cellup.commands import COMPOSE_ROUTER, DAEMONS, CellCommand, compose_argv, daemon_argv

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "compose.yaml"
needs_compose = pytest.mark.skipif(
    shutil.which("docker-compose") is None, reason="docker-compose not installed"
)


def raw_commands(text: str) -> dict[str, list[str]]:
    """Each top-level service's one-line JSON `command:` as written in the file."""
    commands: dict[str, list[str]] = {}
    service = None
    for line in text.splitlines():
        header = re.match(r"^  ([a-z][a-z0-9_-]*):\s*$", line)
        if header:
            service = header.group(1)
        found = re.match(r"^    command: (\[.*\])\s*$", line)
        if found and service:
            commands[service] = json.loads(found.group(1))
    return commands


def resolved_commands(text: str) -> dict[str, list[str]]:
    """Each service's command from `docker-compose config` output (block lists)."""
    commands: dict[str, list[str]] = {}
    service, in_command = None, False
    for line in text.splitlines():
        header = re.match(r"^  ([a-z][a-z0-9_-]*):\s*$", line)
        if header:
            service, in_command = header.group(1), False
        elif line.startswith("    command:"):
            in_command = True
            commands[service or "?"] = []
        elif in_command and line.startswith("    - "):
            commands[service or "?"].append(line[6:].strip("'\""))
        elif not line.startswith("    -"):
            in_command = False
    return commands


def test_compose_commands_are_the_builders() -> None:
    commands = raw_commands(COMPOSE.read_text())
    assert set(DAEMONS) <= set(commands), (
        f"compose.yaml lacks a one-line command for {set(DAEMONS) - set(commands)}"
    )
    for daemon in DAEMONS:
        assert commands[daemon] == compose_argv(daemon), (
            f"compose.yaml's {daemon} command drifted from commands.py"
        )


def test_compose_router_service_uses_the_official_image_and_our_config() -> None:
    text = COMPOSE.read_text()
    assert re.search(r"^    image: eclipse/zenoh:", text, re.M)
    assert raw_commands(text)["router"] == ["-c", "/etc/zenohd/zenohd.json5"]
    assert (ROOT / "deploy" / "zenohd.json5").exists()
    assert COMPOSE_ROUTER == "tcp/router:7447"
    assert not re.search(r"^(name|develop):", text, re.M), (
        "docker-compose 1.29 rejects top-level name/develop"
    )


@needs_compose
def test_docker_compose_validates_offline() -> None:
    result = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr


@needs_compose
def test_docker_compose_interpolates_cell_and_scenario_like_the_builder() -> None:
    env = {**os.environ, "WORKCELL_CELL": "b", "WORKCELL_SCENARIO": "two.toml"}
    result = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert result.returncode == 0, result.stderr
    resolved = resolved_commands(result.stdout)
    expected = CellCommand(
        connect=COMPOSE_ROUTER, cell="b", scenario="/workcell/scenarios/two.toml"
    )
    for daemon in DAEMONS:
        assert resolved[daemon] == daemon_argv(expected, daemon)


@needs_compose
def test_docker_compose_rejects_a_broken_file(tmp_path: Path) -> None:
    """The validation can fail: an unknown key is refused (so the test above means something)."""
    broken = tmp_path / "compose.yaml"
    broken.write_text(
        COMPOSE.read_text().replace("    restart: unless-stopped\n", "    restartt: no\n", 1)
    )
    (tmp_path / "Dockerfile").write_text("FROM scratch\n")
    result = subprocess.run(
        ["docker-compose", "-f", str(broken), "config", "-q"], capture_output=True, timeout=60
    )
    assert result.returncode != 0
