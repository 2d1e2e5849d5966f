"""`workcell plot`: pictures of joint space, of the blocked fore-tip cloud and of a planned path.

    workcell plot --scene FILE [--from t1,t2,t3 --to t1,t2,t3] [--step DEG] [--method M] --out DIR

Writes into DIR:
- `slices.png`   the BLOCKED units as θ2–θ3 slices at the base angles the obstacles reach
                 (the style of figs 4.7–4.39);
- `foretips.png` the fore-tip positions of BLOCKED configurations, obstacles and static
                 environment apart, top and side views (figs 6.12–6.16);
- `path.png`     the arm drawn at the via points of the planned path, top and side views,
                 one panel per configuration (figs 6.17–6.28).
`workcell up --plot FILE` adds joint angles and motor currents over time (`plot_trace`).
Needs the `plot` extra (matplotlib); it is a tool, so it may use the planner's library.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from cell.grid import JointGrid
from cell.robot import BENCH_Z_MM, REACH_MM, elbow_and_foretip
from protocol.runtime import joint_angles

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from services.cellup.report import Trace

log = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]
MAX_SLICES = 12
MAX_PATH_PANELS = 12


def _figure(width_in: float, height_in: float) -> Figure:
    """A figure on the non-interactive backend (no display needed)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout="constrained")


def blocked_angles(blocked: BoolArray, grid: JointGrid) -> FloatArray:
    """The node angles (n, 3) of every BLOCKED unit."""
    return grid.angles(np.argwhere(blocked))


def slice_indices(blocked: BoolArray, count: int = MAX_SLICES) -> npt.NDArray[np.int64]:
    """Up to `count` θ1 indices, evenly spread over the base angles that have BLOCKED units."""
    rows = np.flatnonzero(blocked.any(axis=(1, 2)))
    if rows.size <= count:
        return rows
    return rows[np.linspace(0, rows.size - 1, count).round().astype(np.int64)]


def plot_slices(blocked: BoolArray, grid: JointGrid, out: Path, title: str = "") -> Path:
    """θ2 (across) by θ3 (up) slices of the BLOCKED units, one panel per base angle."""
    rows = slice_indices(blocked)
    n = max(len(rows), 1)
    cols = min(n, 4)
    fig = _figure(3.2 * cols, 2.8 * math.ceil(n / cols))
    t2, t3 = grid.axis_deg(1), grid.axis_deg(2)
    half = grid.step_deg / 2
    extent = (t2[0] - half, t2[-1] + half, t3[0] - half, t3[-1] + half)
    for i, row in enumerate(rows):
        ax = fig.add_subplot(math.ceil(n / cols), cols, i + 1)
        ax.imshow(
            blocked[row].T,
            origin="lower",
            extent=extent,
            cmap="Greys",
            vmin=0,
            vmax=1,
            aspect="auto",
            interpolation="nearest",
        )
        ax.set_title(
            f"θ1 = {grid.axis_deg(0)[row]:g}°  ({int(blocked[row].sum())} blocked)", fontsize=9
        )
        ax.set_xlabel("θ2 shoulder (°)", fontsize=8)
        ax.set_ylabel("θ3 elbow (°)", fontsize=8)
    if not len(rows):
        fig.add_subplot(1, 1, 1).text(0.5, 0.5, "no BLOCKED units", ha="center", va="center")
    fig.suptitle(
        title
        or f"BLOCKED units of joint space, {grid.step_deg:g}° grid ({int(blocked.sum())} units)"
    )
    fig.savefig(out, dpi=110)
    return out


def plot_foretips(layers: Sequence[tuple[str, BoolArray, str]], grid: JointGrid, out: Path) -> Path:
    """Fore-tip positions of BLOCKED configurations; `layers` = (label, blocked, colour)."""
    fig = _figure(11, 5)
    top, side = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for label, blocked, colour in layers:
        _, tips = elbow_and_foretip(blocked_angles(blocked, grid))
        radial = np.hypot(tips[:, 0], tips[:, 1])
        top.scatter(
            tips[:, 1], tips[:, 0], s=2, c=colour, label=f"{label} ({len(tips)})", alpha=0.5
        )
        side.scatter(radial, tips[:, 2], s=2, c=colour, alpha=0.5)
    top.set(
        xlabel="Y (mm, along the bench)",
        ylabel="X (mm, front to back)",
        title="top view",
        aspect="equal",
    )
    side.set(xlabel="distance from the base axis (mm)", ylabel="Z (mm)", title="side view")
    side.axhline(BENCH_Z_MM, color="saddlebrown", lw=1, label="bench top")
    top.legend(loc="upper right", fontsize=8, markerscale=4)
    fig.suptitle("Fore-tip positions of BLOCKED configurations (figs 6.12–6.16)")
    fig.savefig(out, dpi=110)
    return out


def plot_path(path_deg: FloatArray, obstacles: Sequence[Any], out: Path) -> Path:
    """The arm at each via point of the path: small multiples, top view above side view."""
    path = np.asarray(path_deg, dtype=np.float64).reshape(-1, 3)
    if len(path) > MAX_PATH_PANELS:
        path = path[np.linspace(0, len(path) - 1, MAX_PATH_PANELS).round().astype(np.int64)]
    n = len(path)
    cols = min(n, 6)
    rows = math.ceil(n / cols)
    fig = _figure(2.4 * cols, 4.8 * rows)
    elbows, tips = elbow_and_foretip(path)
    footprints = [np.asarray(o.footprint_xy(), dtype=np.float64) for o in obstacles]
    # Side view: each obstacle's extent in distance from the base axis and in height.
    extents = [
        (
            np.hypot(f[:, 0], f[:, 1]).min(),
            np.hypot(f[:, 0], f[:, 1]).max(),
            o.bounds()[0][2],
            min(o.bounds()[1][2], REACH_MM),
        )
        for f, o in zip(footprints, obstacles, strict=True)
    ]
    for i in range(n):
        r, c = divmod(i, cols)
        top = fig.add_subplot(2 * rows, cols, 2 * r * cols + c + 1)
        side = fig.add_subplot(2 * rows, cols, (2 * r + 1) * cols + c + 1)
        chain = np.vstack([np.zeros(3), elbows[i], tips[i]])
        for poly in footprints:
            top.fill(poly[:, 1], poly[:, 0], color="0.2", alpha=0.7)
        top.plot(tips[: i + 1, 1], tips[: i + 1, 0], ":", color="tab:blue", lw=1)
        top.plot(chain[:, 1], chain[:, 0], "-o", color="tab:orange", lw=3, ms=3)
        top.set(
            xlim=(-REACH_MM, REACH_MM),
            ylim=(-REACH_MM, REACH_MM),
            aspect="equal",
            xticks=[],
            yticks=[],
        )
        top.set_title(", ".join(f"{a:g}" for a in np.round(path[i], 1)), fontsize=8)
        side.axhline(BENCH_Z_MM, color="saddlebrown", lw=2)
        for r0, r1, z0, z1 in extents:
            side.fill([r0, r1, r1, r0], [z0, z0, z1, z1], color="0.2", alpha=0.35)
        side.plot(
            np.hypot(chain[:, 0], chain[:, 1]), chain[:, 2], "-o", color="tab:orange", lw=3, ms=3
        )
        side.set(
            xlim=(-50, REACH_MM),
            ylim=(BENCH_Z_MM - 20, REACH_MM),
            aspect="equal",
            xticks=[],
            yticks=[],
        )
    fig.suptitle(
        "The arm along the planned path (figs 6.17–6.28): top view (X up, Y across), side view"
    )
    fig.savefig(out, dpi=110)
    return out


def plot_trace(trace: Trace, out: Path) -> Path:
    """Joint angles (controller STATE) and motor currents (sim) over time."""
    fig = _figure(11, 6)
    angles, currents = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2, sharex=None)
    t0 = min([*trace.state_t[:1], *trace.currents_t[:1]], default=0.0)
    q = np.asarray(trace.q_deg, dtype=np.float64).reshape(-1, 3)
    i = np.asarray(trace.currents_a, dtype=np.float64).reshape(-1, 3)
    for j, name in enumerate(("θ1 base", "θ2 shoulder", "θ3 elbow")):
        angles.plot(np.asarray(trace.state_t) - t0, q[:, j], label=name)
        currents.plot(np.asarray(trace.currents_t) - t0, i[:, j], label=name, lw=0.6)
    angles.set(ylabel="joint angle (°)", title="joint angles (controller STATE)")
    currents.set(xlabel="time (s)", ylabel="motor current (A)", title="motor currents (sim)")
    angles.legend(fontsize=8)
    currents.legend(fontsize=8)
    fig.savefig(out, dpi=110)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The `workcell plot` options."""
    parser = argparse.ArgumentParser(prog="workcell plot", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scene", type=Path, required=True, help="scene TOML (obstacles, optional [task])"
    )
    parser.add_argument(
        "--from",
        dest="start",
        type=joint_angles,
        default=None,
        help="start t1,t2,t3 (°; default: the scene's task)",
    )
    parser.add_argument(
        "--to",
        dest="goal",
        type=joint_angles,
        default=None,
        help="goal t1,t2,t3 (°; default: the scene's task)",
    )
    parser.add_argument("--step", type=float, default=5.0, help="grid step in degrees (default 5)")
    parser.add_argument(
        "--method", default="exact", choices=("exact", "slices", "spheres"), help="C-space method"
    )
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell plot`."""
    from cell.cspace import blocked_units
    from cell.scene import load_scene
    from cell.static_env import static_blocked

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv[1:])
    try:
        scene = load_scene(args.scene)
        grid = JointGrid(step_deg=args.step)
    except (OSError, ValueError) as err:
        print(f"workcell plot: {err}", file=sys.stderr)  # one line, whatever logging does
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    dynamic = blocked_units(scene.obstacles, grid, method=args.method)
    static = static_blocked(grid)
    written = [
        plot_slices(
            dynamic,
            grid,
            args.out / "slices.png",
            f"{args.scene.name}: BLOCKED units ({args.method})",
        ),
        plot_foretips(
            [
                ("static environment", static & ~dynamic, "tab:brown"),
                ("obstacles", dynamic, "black"),
            ],
            grid,
            args.out / "foretips.png",
        ),
    ]
    if args.start or args.goal or scene.task:
        from services.planner.cli import plan_offline
        from services.planner.config import load_config
        from services.planner.search import NoPath
        from services.planner.world import Infeasible

        cfg = dataclasses.replace(load_config(None), step_deg=args.step)
        try:
            planned = plan_offline(cfg, args.scene, args.start, args.goal)
        except (NoPath, Infeasible) as err:
            log.error("workcell plot: no path: %s", err)
            return 1
        path_deg = np.asarray(planned["path"], dtype=np.float64)
        written.append(plot_path(path_deg, scene.obstacles, args.out / "path.png"))
    else:
        log.info("no --from/--to and no [task] in the scene: no path picture")
    for path in written:
        log.info("wrote %s", path)
    return 0
