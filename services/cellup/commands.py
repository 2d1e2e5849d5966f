"""Each daemon's command line, built in one place for `workcell up` and for compose.yaml.

`workcell up` runs these argv lists as local processes against an embedded router on
127.0.0.1; compose.yaml lists the same argv lists as container commands against the
`router` service.  tests/cellup/test_compose.py checks that compose.yaml still says
exactly what `compose_argv` builds, so the two cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

DAEMONS: tuple[str, ...] = ("sim", "vision", "planner", "controller")
"""Start order.  Stop order is the reverse, so the controller parks while the sim still answers."""
COMPOSE_SERVICES: tuple[str, ...] = (*DAEMONS, "operator")
"""compose.yaml's services besides the router: the daemons and the operator that plays the
scenario's tasks (inside `workcell up` the operator is the launcher itself)."""

ROUTER_PORT = 7447
COMPOSE_ROUTER = f"tcp/router:{ROUTER_PORT}"
DEFAULT_SCENARIO = "demo_beer_can.toml"
"""The §6.6 demonstration (pick at +30°, place at +150°, a beer can put down meanwhile)."""
COMPOSE_SCENARIO = f"/workcell/scenarios/${{WORKCELL_SCENARIO:-{DEFAULT_SCENARIO}}}"
COMPOSE_CELL = "${WORKCELL_CELL:-rm501}"
"""Interpolated by compose, so one file runs any cell: `WORKCELL_CELL=b docker compose up`."""


def compose_secret(party: str) -> str:
    """Where compose mounts `party`'s credentials (secret `workcell-<party>`: its line only)."""
    return f"/run/secrets/workcell-{party}"


@dataclass(frozen=True, slots=True)
class CellCommand:
    """What the cell's daemons are told.

    Args:
        connect: the router endpoint every daemon connects to in client mode.
        cell: the `<cell>` part of every key-expression.
        scenario: the scenario file the sim plays.
        links: per daemon, `PARTY=URL` links (the serial lines of fig 3.12) replacing zenoh.
        g64: the controller's register map URL; None = the sim, over Zenoh through the router.
        serial_g64: the sim also emulates the serial G64 bridge on a pseudo-terminal.
        credentials: the users file each daemon authenticates with (`--credentials`);
            None: the daemon's default, the cell's own file.
        contacts: the sim's contact file (`workcell sim --contacts`); None: none.
        extra: per daemon, further arguments appended verbatim (e.g. `-v`).
    """

    connect: str
    cell: str = "rm501"
    scenario: str = COMPOSE_SCENARIO
    links: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    g64: str | None = None
    serial_g64: bool = False
    credentials: str | None = None
    contacts: str | None = None
    extra: Mapping[str, Sequence[str]] = field(default_factory=dict)


def router_argv(listen: str, cells: Sequence[str]) -> list[str]:
    """`workcell router` listening on `listen` (e.g. `tcp/127.0.0.1:7447`), admitting the
    parties of `cells` (authenticated, under the access table of `protocol.acl`)."""
    return ["router", "--listen", listen, *(arg for cell in cells for arg in ("--cell", cell))]


def bus_argv(cmd: CellCommand, daemon: str) -> list[str]:
    """The protocol.runtime.add_bus_arguments part: client mode against the router."""
    argv = ["--mode", "client", "--connect", cmd.connect, "--cell", cmd.cell]
    if cmd.credentials is not None:
        argv += ["--credentials", cmd.credentials]
    for party, url in sorted(cmd.links.get(daemon, {}).items()):
        argv += ["--link", f"{party}={url}"]
    return argv


def daemon_argv(cmd: CellCommand, daemon: str) -> list[str]:
    """The argv (after `workcell`) that starts `daemon` for this cell."""
    if daemon == "sim":
        own = ["sim", "--scenario", cmd.scenario, *(["--serial-g64"] if cmd.serial_g64 else [])]
        own += ["--contacts", cmd.contacts] if cmd.contacts else []
    elif daemon == "controller":
        own = ["controller", "--g64", cmd.g64 or f"zenoh:?mode=client&connect={cmd.connect}"]
    elif daemon in ("vision", "planner"):
        own = [daemon]
    elif daemon == "operator":
        own = ["operator", "--scenario", cmd.scenario]
    else:
        raise ValueError(
            f"unknown daemon {daemon!r}; expected one of {', '.join(COMPOSE_SERVICES)}"
        )
    return [*own, *bus_argv(cmd, daemon), *cmd.extra.get(daemon, ())]


def compose_argv(daemon: str) -> list[str]:
    """The command compose.yaml gives `daemon`'s container (entrypoint `workcell`)."""
    cmd = CellCommand(connect=COMPOSE_ROUTER, cell=COMPOSE_CELL, credentials=compose_secret(daemon))
    return daemon_argv(cmd, daemon)
