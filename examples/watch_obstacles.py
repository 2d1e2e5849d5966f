"""Watch the bench: print vision's reports — a change (ENVIRONMENT-CHANGED), the world it
sends the planner (its BLOCKED units, counted) and the bench becoming empty (ALL-CLEAR).

    python examples/watch_obstacles.py --count 3

As `follow_arm.py`, it listens as the read-only observer.  A BLOCKED transfer comes as
START-OF-FILE, BLOCKED pieces and END-OF-FILE; `TransferReceiver` puts it together (one per
sender, checked piece by piece) and `decode_blocked` gives the grid of BLOCKED units.
"""

from __future__ import annotations

import argparse
import asyncio

from protocol.codes import Code
from protocol.messages import CONTENT_BLOCKED, AllClear, EnvironmentChanged
from protocol.runtime import add_bus_arguments, bus_config_from_args, open_bus
from protocol.transfer import TransferReceiver, decode_blocked

WATCHED = (
    Code.ENVIRONMENT_CHANGED,
    Code.ALL_CLEAR,
    Code.START_OF_FILE,
    Code.BLOCKED,
    Code.END_OF_FILE,
)


async def watch(args: argparse.Namespace) -> None:
    config = bus_config_from_args(args).as_observer()
    async with open_bus(config, "operator") as bus:  # hears as the operator, logs in as observer
        receiver = TransferReceiver(CONTENT_BLOCKED)
        async with bus.subscribe(*WATCHED, sender="vision", recipient="*") as inbox:
            worlds = 0
            async with asyncio.timeout(args.timeout):
                async for envelope in inbox:
                    msg = envelope.message
                    if isinstance(msg, EnvironmentChanged):
                        print(f"environment changed ({msg.reason}) to {envelope.key.recipient}")
                    elif isinstance(msg, AllClear):
                        print("all clear: the bench is empty")
                    elif envelope.key.recipient == "planner":
                        body = receiver.offer(msg, envelope.key.sender)
                        if body is None:
                            continue
                        if body == b"":
                            print("world: no obstacles")
                        else:
                            step_deg, units = decode_blocked(body)
                            print(
                                f"world: {int(units.sum())} BLOCKED units on a {step_deg:g}° grid"
                            )
                        worlds += 1
                        if worlds == args.count:
                            return


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--count", type=int, default=0, help="stop after this many worlds (0: never)"
    )
    parser.add_argument("--timeout", type=float, default=3600.0, help="give up after this long (s)")
    add_bus_arguments(parser)
    asyncio.run(watch(parser.parse_args()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
