"""Follow the arm: print the controller's STATE (configuration, mode, drive) as it comes.

    python examples/follow_arm.py --count 20

It joins as the cell's read-only `observer` (`BusConfig.as_observer`: the router lets it
hear every message of its cell and put none).  STATE goes from the controller to the planner
(and to vision on a serial link of its own); an observer needs no guess at the recipient:
`recipient="*"` hears it whoever it is addressed to.
"""

from __future__ import annotations

import argparse
import asyncio

from protocol.codes import Code
from protocol.messages import State
from protocol.runtime import add_bus_arguments, bus_config_from_args, open_bus


async def follow(args: argparse.Namespace) -> None:
    config = bus_config_from_args(args).as_observer()
    async with open_bus(config, "operator") as bus:  # hears as the operator, logs in as observer
        async with bus.subscribe(Code.STATE, sender="controller", recipient="*") as states:
            seen = 0
            async with asyncio.timeout(args.timeout):
                async for envelope in states:
                    state = envelope.message
                    assert isinstance(state, State)
                    q = ", ".join(f"{v:7.2f}" for v in state.q_deg)
                    print(f"{state.t:.3f}  q = ({q}) deg  {state.mode:<12} dacs {state.dacs}")
                    seen += 1
                    if seen == args.count:
                        return


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=0, help="stop after this many (0: never)")
    parser.add_argument("--timeout", type=float, default=3600.0, help="give up after this long (s)")
    add_bus_arguments(parser)
    asyncio.run(follow(parser.parse_args()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
