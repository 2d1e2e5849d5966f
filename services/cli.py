"""`workcell COMMAND ...`: one console script; each command lives with the package that owns it.

A command module exposes `main(argv: list[str]) -> int` and builds its own argparse
parser with `prog="workcell COMMAND"`.  Modules are imported only when their command runs,
so `workcell --help` is instant and a broken optional part cannot break the rest.

A bad invocation or a failure the user can act on (a malformed option, an unreadable file,
a link that will not open: ValueError, OSError, WorkcellError, alone or in an exception
group) is one line on stderr and exit status 1, not a traceback; `WORKCELL_TRACEBACK=1` shows
the traceback.  Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import importlib
import os
import sys
from importlib.metadata import PackageNotFoundError, version

from protocol.errors import WorkcellError

USER_ERRORS = (ValueError, OSError, WorkcellError)
"""What a user's input or environment can cause: reported in one line."""

COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("services.cellup.cli", "run the whole cell: router, sim, vision, planner, controller"),
    "router": ("protocol.cli", "run an embedded Zenoh router (access control on)"),
    "acl": ("protocol.cli", "write the router's access-control config and the cell's secrets"),
    "send": ("protocol.cli", "publish one protocol message"),
    "watch": ("protocol.cli", "print decoded protocol traffic"),
    "bridge": ("services.cellup.bridge", "join a serial line to the Zenoh network as one party"),
    "cspace": ("cell.cli", "transform a scene into BLOCKED units of joint space"),
    "sim": ("sim.cli", "run the simulator daemon"),
    "render": ("sim.cli", "render one camera frame of a scene"),
    "vision": ("services.vision.cli", "run the vision daemon (or `vision learn NAME`)"),
    "detect": ("services.vision.cli", "detect obstacles in one image"),
    "planner": ("services.planner.cli", "run the planner daemon"),
    "plan": ("services.planner.cli", "plan a path offline for a scene"),
    "task": ("services.planner.cli", "send a task to a running planner"),
    "operator": ("services.cellup.operator", "play a scenario's tasks to a running cell"),
    "controller": ("services.controller.cli", "run the controller daemon"),
    "monitor": ("services.monitor.cli", "serve a live web page of the cell on 127.0.0.1"),
    "record": ("services.recorder.cli", "record every message of the cell to an MCAP file"),
    "replay": ("services.recorder.cli", "put a recording's messages back onto the bus"),
    "report": (
        "services.recorder.offline",
        "the report and trace plot of a recorded run",
    ),
    "plot": ("services.cellup.plot", "draw joint-space slices, fore-tip clouds and planned paths"),
    "bench": ("services.cellup.bench", "print the dissertation's headline figures beside ours"),
    "soak": (
        "services.cellup.soak",
        "fault campaign: random runs of the cell with faults injected",
    ),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: workcell [--version] COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "`workcell help COMMAND` (or `workcell COMMAND --help`) describes one command."]
    return "\n".join(lines)


def package_version() -> str:
    """The installed distribution's version ("unknown" when run from a bare source tree)."""
    try:
        return version("workcell")
    except PackageNotFoundError:
        return "unknown"


def _user_error(err: BaseException) -> BaseException | None:
    """The first user-caused error in `err` (or in its exception group), else None."""
    if isinstance(err, BaseExceptionGroup):
        found = [_user_error(e) for e in err.exceptions]
        return next((e for e in found if e is not None), None)
    return err if isinstance(err, USER_ERRORS) else None


def main(argv: list[str] | None = None) -> int:
    """Dispatch to the command's module."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if args[0] in ("-V", "--version"):
        print(f"workcell {package_version()}")
        return 0
    if args[0] == "help":
        if len(args) == 1:
            print(_usage())
            return 0
        args = [args[1], "--help"]
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"workcell: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    try:
        code: int = module.main([name, *rest])
    except BaseException as err:
        user = _user_error(err)
        if user is None or os.environ.get("WORKCELL_TRACEBACK"):
            raise
        print(f"workcell {name}: {user}", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    raise SystemExit(main())
