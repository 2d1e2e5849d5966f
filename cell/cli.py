"""`workcell cspace`: transform a scene into BLOCKED units of joint space.

    workcell cspace --scene FILE [--step DEG] [--method exact|slices|spheres]
                    [--refine-mm MM] [--static] [--out BLOCKED.npy] [--json]

Writes a boolean array with axes (θ1, θ2, θ3), nodes from each lower limit to each
upper limit inclusive (`numpy.load` reads it), and prints the BLOCKED count and the
time taken, apart from the once-per-process load of the compiled kernel (one JSON object
with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from cell.cspace import METHODS, REFINE_STOP_MM, blocked_units, warm_up
from cell.grid import JointGrid
from cell.scene import load_scene
from cell.static_env import static_blocked

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="workcell cspace", description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", type=Path, required=True, help="scene TOML file")
    p.add_argument("--step", type=float, default=5.0, help="grid step in degrees (default 5)")
    p.add_argument("--method", choices=METHODS, default="exact", help="transform (default exact)")
    p.add_argument(
        "--refine-mm",
        type=float,
        default=REFINE_STOP_MM,
        help=f"exact: stop refining a unit this close (default {REFINE_STOP_MM:g} mm)",
    )
    p.add_argument(
        "--static",
        action="store_true",
        help="also block the static environment (the bench top; cached)",
    )
    p.add_argument("--out", type=Path, help="write the BLOCKED array here (.npy)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def main(argv: list[str]) -> int:
    """Run the command; argv[0] is the command name."""
    args = _parser().parse_args(argv[1:])
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        grid = JointGrid(args.step)
        scene = load_scene(args.scene)
    except (OSError, ValueError) as err:
        print(f"workcell cspace: {err}", file=sys.stderr)
        return 2
    load_s = warm_up()  # reported apart: a process pays it once, a daemon at start
    start = time.perf_counter()
    try:
        blocked = blocked_units(
            scene.obstacles, grid, method=args.method, refine_stop_mm=args.refine_mm
        )
    except ValueError as err:  # a model that cannot represent an obstacle
        print(f"workcell cspace: {err}", file=sys.stderr)
        return 2
    elapsed_s = time.perf_counter() - start
    if args.static:
        blocked |= static_blocked(grid)
    if args.out is not None:
        try:
            np.save(args.out, blocked, allow_pickle=False)
        except OSError as err:
            print(f"workcell cspace: cannot write {args.out}: {err}", file=sys.stderr)
            return 1
    result = {
        "scene": str(args.scene),
        "method": args.method,
        "step_deg": grid.step_deg,
        "shape": list(grid.shape),
        "units": grid.size,
        "obstacles": len(scene.obstacles),
        "blocked": int(blocked.sum()),
        "static": bool(args.static),
        "time_s": round(elapsed_s, 6),
        "kernel_load_s": round(load_s, 3),
        "out": None if args.out is None else str(args.out),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{result['blocked']} of {grid.size} units BLOCKED "
            f"({args.method}, {grid.step_deg:g}°, {len(scene.obstacles)} obstacle(s)) "
            f"in {elapsed_s * 1000:.1f} ms (+ {load_s:.2f} s loading the compiled kernel)"
            + (f"; written to {args.out}" if args.out else "")
        )
    return 0
