"""`python -m services.controller`: the same as `workcell controller`."""

from __future__ import annotations

import sys

from services.controller.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["controller", *sys.argv[1:]]))
