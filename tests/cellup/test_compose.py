"""compose.yaml says what the argv builder of `workcell up` says, docker-compose accepts it,
and the cell it describes is guarded: authentication and access control on, the router's
port published on the host's loopback only."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from protocol.acl import router_config_json5
from protocol.cli import COMPOSE_DICTIONARY
from protocol.runtime import DEFAULT_LEASE_S
from services.cellup.commands import (
    COMPOSE_ROUTER,
    COMPOSE_SERVICES,
    CellCommand,
    compose_argv,
    compose_secret,
    daemon_argv,
)

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "compose.yaml"
ROUTER_CONFIG = ROOT / "deploy" / "zenohd.json5"
DEPLOY_CELLS, DEPLOY_LISTEN = ["rm501"], ["tcp/0.0.0.0:7447"]
"""What deploy/zenohd.json5 was made for (`workcell acl --cell rm501 --listen ... --out deploy`)."""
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
    assert set(COMPOSE_SERVICES) <= set(commands), (
        f"compose.yaml lacks a one-line command for {set(COMPOSE_SERVICES) - set(commands)}"
    )
    for daemon in COMPOSE_SERVICES:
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
    for daemon in COMPOSE_SERVICES:
        expected = CellCommand(
            connect=COMPOSE_ROUTER,
            cell="b",
            scenario="/workcell/scenarios/two.toml",
            credentials=compose_secret(daemon),
        )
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


def read_json5(text: str) -> dict[str, object]:
    """The generated config: `//` comment lines, then plain JSON."""
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))
    config: dict[str, object] = json.loads(body)
    return config


def test_the_shipped_router_config_is_the_generated_one_with_auth_and_acl_on() -> None:
    text = ROUTER_CONFIG.read_text()
    assert text == router_config_json5(
        DEPLOY_CELLS, COMPOSE_DICTIONARY, DEPLOY_LISTEN, DEFAULT_LEASE_S
    ), "deploy/zenohd.json5 drifted from protocol/acl.py: re-run `workcell acl ... --out deploy`"
    config = read_json5(text)
    assert config["transport"]["auth"]["usrpwd"] == {"dictionary_file": COMPOSE_DICTIONARY}  # type: ignore[index]
    acl = config["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"  # type: ignore[index]
    assert config["scouting"] == {"multicast": {"enabled": False}}


def service_lists(text: str) -> dict[str, dict[str, list[str]]]:
    """service → list-valued key (ports, secrets, volumes, command) → items, from the
    `docker-compose config` output (block style, two-space indents)."""
    services: dict[str, dict[str, list[str]]] = {}
    section, service, field = "", "", ""
    for line in text.splitlines():
        if re.match(r"^[a-z]", line):
            section, service = line.rstrip(":"), ""
        elif section == "services" and re.match(r"^  [a-z][a-z0-9_-]*:$", line):
            service = line.strip().rstrip(":")
            services[service] = {}
        elif service and re.match(r"^    [a-z_]+:", line):
            field = line.strip().split(":")[0]
        elif service and line.startswith("    - "):
            services[service].setdefault(field, []).append(line[6:].strip("'\""))
    return services


@needs_compose
def test_docker_compose_guards_the_cell() -> None:
    """Only the router publishes a port, on the host's loopback, with its users file mounted
    where its config looks; every daemon authenticates with its own secret."""
    result = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    services = service_lists(result.stdout)
    published = {name for name, lists in services.items() if lists.get("ports")}
    assert published == {"router"}
    assert all(p.startswith("127.0.0.1:") for p in services["router"]["ports"])
    router_secret = COMPOSE_DICTIONARY.removeprefix("/run/secrets/")
    assert services["router"]["secrets"] == [f"source: {router_secret}"]
    assert any(v.endswith(":/etc/zenohd/zenohd.json5:ro") for v in services["router"]["volumes"])
    for daemon in COMPOSE_SERVICES:
        secret = compose_secret(daemon)
        assert services[daemon]["secrets"] == [f"source: {secret.removeprefix('/run/secrets/')}"]
        command = services[daemon]["command"]
        assert command[command.index("--credentials") + 1] == secret
    assert "deploy/credentials/" in (ROOT / ".gitignore").read_text()
