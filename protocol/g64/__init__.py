"""The G64 bus (§3.5): the register map, its backends, and the arm façade the controller uses.

async with open_register_map(args.g64) as regmap:
    arm = G64Arm(regmap)
    reading = await arm.cycle((0x80, 0x80, 0x80))
"""

from __future__ import annotations

from collections.abc import Callable

from protocol.g64.arm import (
    ArmReading,
    EncoderUnwrapper,
    G64Arm,
    counts_to_raw,
)
from protocol.g64.memory import MemoryRegisterMap
from protocol.g64.registers import RegisterMap
from protocol.g64.remote import DEFAULT_TIMEOUT_S, RemoteRegisterMap, serve_register_map
from protocol.keys import DEFAULT_CELL
from protocol.transport import Transport, open_transport, split_query

__all__ = [
    "ArmReading",
    "EncoderUnwrapper",
    "G64Arm",
    "MemoryRegisterMap",
    "RegisterMap",
    "RemoteRegisterMap",
    "counts_to_raw",
    "open_register_map",
    "serve_register_map",
]


def open_register_map(
    url: str,
    *,
    cell: str = DEFAULT_CELL,
    party: str = "controller",
    timeout_s: float = DEFAULT_TIMEOUT_S,
    retries: int = 2,
    open_link: Callable[[str], Transport] = open_transport,
) -> RegisterMap:
    """The register map a `--g64 URL` names (use as `async with open_register_map(url) as regmap`).

    URLs: `memory://` (an in-process MemoryRegisterMap); any transport URL
    (`zenoh[:?…]`, a serial line: `serial:///dev/ttyX?baud=…`, `/dev/ttyX`, a pyserial URL
    such as `rfc2217://HOST:PORT`; `memory://NAME`) for a remote map
    served over that transport, with `server=PARTY` in the query naming who serves
    it (default "sim").  `timeout_s` and `retries` apply to each remote cycle.
    `open_link` builds the transport from its URL; a daemon passes its bus config's
    (`protocol.runtime.BusConfig.link`), so the map's session has the party's credentials.
    """
    if url in ("memory://", "memory:"):
        return MemoryRegisterMap()
    transport_url, taken = split_query(url, {"server"})
    server = taken.get("server", "sim")
    return RemoteRegisterMap(
        open_link(transport_url),
        cell,
        server,
        timeout_s,
        party=party,
        retries=retries,
        owns_transport=True,
    )
