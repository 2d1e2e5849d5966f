"""`python -m services.vision`: the vision daemon (same as `workcell vision`)."""

from __future__ import annotations

import sys

from services.vision.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["vision", *sys.argv[1:]]))
