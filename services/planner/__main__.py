"""`python -m services.planner`: the same as `workcell planner`."""

from __future__ import annotations

import sys

from services.planner.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["planner", *sys.argv[1:]]))
