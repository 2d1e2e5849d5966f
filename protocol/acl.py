"""Who may say what to whom: the cell's one access table, and the router's ACL derived from it.

`SENDS` is the message catalogue (docs/ARCHITECTURE.md §4, docs/INTERFACES.md) as a table: for
each sender, for each recipient, the messages it may send.  From it, `access_control`
builds zenoh's `access_control` config, enforced by the router (default: deny):

* a party may put only `workcell/<cell>/<itself>/<recipient>/<message>` for the
  (recipient, message) pairs of its row: a forged `<from>` or an uncatalogued message
  is dropped at the router (zenoh drops denied puts silently);
* it may declare only its own liveliness token (`protocol.keys.alive`), so nobody can
  hide another party's death or fake its presence;
* it may subscribe to, and receive, what is addressed to it, plus what `OVERHEARS`
  lists (vision follows the arm from the controller's STATE to the planner);
* every party may watch the cell's liveliness tokens and learn the cell's
  subscriptions (its publishers' matching status needs them); neither is secret;
* `observer` (`workcell watch`, the zenoh CLI, monitors) subscribes to and receives
  everything of the cell, puts nothing and declares no token; the `operator` of
  `workcell up` receives everything too and sends TASKs.

Users are `<role>@<cell>` (`protocol.credentials`), so a router serving several cells
keeps each cell's parties inside their own cell.  The rules name the cell, never `*`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any, Final

from protocol.codes import PARTIES, Code
from protocol.keys import ANY, ROOT, alive, everything, key

OBSERVER: Final = "observer"
"""The read-only role: receives everything of its cell, sends nothing."""

ROLES: tuple[str, ...] = (*PARTIES, OBSERVER)
"""Everyone the router knows: the parties of `protocol.codes.PARTIES` and the observer."""

_TRANSFER = (Code.START_OF_FILE, Code.END_OF_FILE)

SENDS: Final[Mapping[str, Mapping[str, frozenset[Code]]]] = {
    "vision": {
        "planner": frozenset({*_TRANSFER, Code.BLOCKED, Code.ENVIRONMENT_CHANGED}),
        "controller": frozenset({Code.ENVIRONMENT_CHANGED, Code.ALL_CLEAR}),
    },
    "planner": {
        "controller": frozenset({*_TRANSFER, Code.TRAJECTORY, Code.LUT_CHANGE, Code.STOP}),
        "operator": frozenset({Code.TASK_RESULT}),
        "vision": frozenset({Code.WORLD_REQUEST}),
    },
    "controller": {
        "planner": frozenset({Code.VIA_POINT, Code.NEW_DEMAND, Code.COLLISION, Code.STATE}),
        # STATE to vision only on a serial link of its own (the arm mask follows it there)
        "vision": frozenset({Code.ROBOT_ENTERING, Code.ROBOT_LEAVING, Code.STATE}),
        "sim": frozenset({Code.G64_REQUEST}),
        "bridge": frozenset({Code.G64_REQUEST}),
    },
    "sim": {
        "vision": frozenset({Code.FRAME}),
        "planner": frozenset({Code.MOTOR_CURRENTS}),
        "controller": frozenset({Code.G64_REPLY}),
        "operator": frozenset({Code.SIM_EVENT}),
    },
    "bridge": {  # a G64 board served over the network (`--g64 …&server=bridge`)
        "controller": frozenset({Code.G64_REPLY}),
    },
    "operator": {
        "planner": frozenset({Code.TASK}),
    },
}
"""sender → recipient → the messages it may send there.  Extend it with the catalogue."""

OVERHEARS: Final[Mapping[str, tuple[tuple[str, str, Code], ...]]] = {
    "vision": (("controller", ANY, Code.STATE),),
}
"""role → (sender, recipient, message) it may receive though not addressed to it."""

HEARS_ALL: Final = frozenset({"operator", OBSERVER})
"""Roles that receive everything of their cell (the console, recorders, monitors)."""


def may_send(sender: str, recipient: str, code: Code) -> bool:
    """True if the catalogue lets `sender` send `code` to `recipient`."""
    return code in SENDS.get(sender, {}).get(recipient, frozenset())


def sent_keys(cell: str, role: str) -> list[str]:
    """The concrete keys `role` may put in `cell`, sorted."""
    return sorted(
        key(cell, role, recipient, code)
        for recipient, codes in SENDS.get(role, {}).items()
        for code in codes
    )


def received_keys(cell: str, role: str) -> list[str]:
    """Key-expressions `role` may subscribe to and receive in `cell`."""
    if role in HEARS_ALL:
        return [everything(cell)]
    own = f"{ROOT}/{cell}/{ANY}/{role}/{ANY}"
    return [own, *(key(cell, s, r, c) for s, r, c in OVERHEARS.get(role, ()))]


def _rule(rule_id: str, flow: str, messages: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def _role_rules(cell: str, role: str) -> list[dict[str, Any]]:
    prefix = f"{cell}/{role}"
    tokens = alive(cell, ANY)
    rules = [
        _rule(f"{prefix}/listen", "ingress", ["declare_subscriber"], received_keys(cell, role)),
        _rule(f"{prefix}/receive", "egress", ["put"], received_keys(cell, role)),
        # matching status: the cell's subscriptions, as the router tells this party of them
        _rule(f"{prefix}/routes", "egress", ["declare_subscriber"], [everything(cell)]),
        _rule(
            f"{prefix}/watch",
            "ingress",
            ["declare_liveliness_subscriber", "liveliness_query"],
            [tokens],
        ),
        _rule(f"{prefix}/tokens", "egress", ["liveliness_token", "reply"], [tokens]),
    ]
    if role != OBSERVER:
        own_token = [alive(cell, role)]
        rules.append(_rule(f"{prefix}/announce", "ingress", ["liveliness_token"], own_token))
    sends = sent_keys(cell, role)
    if sends:
        rules.append(_rule(f"{prefix}/send", "ingress", ["put"], sends))
    return rules


def access_control(cells: Sequence[str]) -> dict[str, Any]:
    """zenoh's `access_control` config for a router serving `cells` (default: deny).

    Raises:
        ValueError: no cell, or a name that is not a key chunk.
    """
    if not cells:
        raise ValueError("access control needs at least one cell")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for cell in dict.fromkeys(cells):  # each cell once, in order
        for role in ROLES:
            role_rules = _role_rules(cell, role)
            subject = f"{role}@{cell}"
            rules += role_rules
            subjects.append({"id": subject, "usernames": [subject]})
            policies.append({"rules": [r["id"] for r in role_rules], "subjects": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_options(cells: Sequence[str], dictionary_file: str) -> dict[str, object]:
    """The zenoh config paths that turn a router-mode session into the cell's guarded router:
    user/password authentication from `dictionary_file` and the access control of `cells`."""
    return {
        "transport/auth/usrpwd/dictionary_file": dictionary_file,
        "access_control": access_control(cells),
    }


def router_config_json5(
    cells: Sequence[str], dictionary_file: str, listen: Sequence[str], lease_s: float
) -> str:
    """A whole zenohd config file (for the official image), as `workcell acl` writes it."""
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tx": {"lease": int(lease_s * 1000), "keep_alive": 4}},
            "auth": {"usrpwd": {"dictionary_file": dictionary_file}},
        },
        "access_control": access_control(cells),
        "plugins_loading": {"enabled": False},
    }
    header = (
        "// The cell's Zenoh router (compose service `router`, image eclipse/zenoh), made by\n"
        f"//   workcell acl {' '.join(f'--cell {c}' for c in cells)}"
        f" {' '.join(f'--listen {e}' for e in listen)} --out DIR\n"
        "// from the access table in protocol/acl.py: do not edit, re-generate.\n"
        "// User/password authentication (the dictionary is a compose secret) and access\n"
        "// control (default deny) are on: only the cell's own parties can command it.\n"
    )
    return header + json.dumps(config, indent=2) + "\n"
