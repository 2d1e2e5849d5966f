"""C-space transform benchmark: our methods beside the dissertation's §4.9 figures.

    .venv/bin/python bench/cspace_bench.py [--quick] [--markdown]

Prints, for the fig 4.5 upright cylinder and for the shipped fig 4.6 scenes, the
BLOCKED count and the transform time at 5° (61 × 29 × 19 = 33,611 units) and 1°
(3.86 M units) for each method, next to the dissertation's 5.9 s (2-D slices) …
29.2 s (polyhedron); a node-by-node python-fcl check of the same 5° grid (what a
user would otherwise do) and the ratio; the over-blocked fraction against dense
sampling; and the cached static environment's load time.  Times are wall-clock
medians of a few runs and CPU seconds (the machine may be shared).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cell.cspace import METHODS, blocked_units
from cell.grid import JointGrid
from cell.obstacles import Box, Cylinder, Obstacle
from cell.reference import rotation_z_to, sampled_blocked_units
from cell.robot import RobotModel, elbow_and_foretip
from cell.scene import load_scene
from cell.static_env import static_blocked

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
MODEL = RobotModel()

FIG_4_5 = {
    "One Sphere": (9.8, 2455),
    "Two Spheres": (15.6, 2366),
    "Hollow Sphere": (25.8, 2476),
    "Simple Polyhedron": (29.2, 1995),
    "2-D Slices": (5.9, 2504),
}
FIG_4_41 = {  # position: (horizontal cylinder, matchbox side (min area), matchbox flat (max area))
    "1.1": (2540, 1425, 2261),
    "1.2": (1890, 975, 1316),
    "1.3": (948, 634, 786),
    "1.4": (1236, 616, 1072),
    "1.5": (1224, 608, 1064),
    "1.6": (1206, 628, 1058),
}
FIG_4_42 = {  # position: (matchbox on end, vertical cylinder, cube)
    "2.1": (978, 854, 1106),
    "2.2": (986, 882, 1050),
    "2.3": (1238, 1364, 1456),
    "2.4": (1914, 1890, 2050),
    "2.5": (1762, 1762, 2044),
}


def timed(fn: Callable[[], object], repeat: int) -> tuple[object, float, float]:
    """(result, median wall s, median CPU s)."""
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, statistics.median(walls), statistics.median(cpus)


def fcl_node_check(obstacles: list[Obstacle], grid: JointGrid) -> np.ndarray:
    """Node-by-node collision with python-fcl: capsules + sphere vs the obstacle shapes."""
    import fcl  # the optional `bench` extra

    objs = []
    for o in obstacles:
        if isinstance(o, Cylinder):
            centre, k, r, half = o._frame
            objs.append(
                fcl.CollisionObject(
                    fcl.Cylinder(r, 2 * half), fcl.Transform(rotation_z_to(np.eye(3)[k]), centre)
                )
            )
        elif isinstance(o, Box):
            centre, rot, half = o._frame
            objs.append(fcl.CollisionObject(fcl.Box(*(2 * half)), fcl.Transform(rot, centre)))
        else:
            raise TypeError(f"no fcl shape for {o}")
    idx = np.indices(grid.shape).reshape(3, -1).T
    elbow, tip = elbow_and_foretip(grid.angles(idx))
    up = fcl.CollisionObject(fcl.Capsule(MODEL.upper_arm_radius_mm, 220.0))
    fore = fcl.CollisionObject(fcl.Capsule(MODEL.forearm_radius_mm, 160.0))
    grip = fcl.CollisionObject(fcl.Sphere(MODEL.gripper_radius_mm))
    out = np.zeros(idx.shape[0], dtype=bool)
    req = fcl.CollisionRequest()
    for i in range(idx.shape[0]):
        e, t = elbow[i], tip[i]
        up.setTransform(fcl.Transform(rotation_z_to(e), e / 2))
        fore.setTransform(fcl.Transform(rotation_z_to(t - e), (e + t) / 2))
        grip.setTransform(fcl.Transform(t))
        out[i] = any(
            fcl.collide(part, o, req, fcl.CollisionResult())
            for o in objs
            for part in (up, fore, grip)
        )
    return out.reshape(grid.shape)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats, 1° only for fig 4.5")
    args = p.parse_args(argv)
    repeat = 1 if args.quick else 3
    g5, g1 = JointGrid(5.0), JointGrid(1.0)
    can = list(load_scene(SCENES / "fig4_5_upright_cylinder.toml").obstacles)
    _, first_s, _ = timed(lambda: blocked_units(can, g5, MODEL), 1)
    print(
        f"First call in this process (numba kernel compiled, or loaded from its cache): "
        f"{first_s:.2f} s; not counted below.\n"
    )

    print(
        "## One obstacle: the fig 4.5 upright cylinder at X = 0, Y = 310 (beer can 60 × 140 mm)\n"
    )
    print("| method | 5° BLOCKED | 5° wall ms | 5° CPU ms | 1° BLOCKED | 1° wall ms | 1° CPU ms |")
    print("|---|---|---|---|---|---|---|")
    exact5_cpu = 0.0
    for m in METHODS:
        b5, w5, c5 = timed(lambda m=m: blocked_units(can, g5, MODEL, m), repeat)
        b1, w1, c1 = timed(lambda m=m: blocked_units(can, g1, MODEL, m), 1)
        if m == "exact":
            exact5_cpu = c5
            exact5 = b5
        cells = [m, int(b5.sum()), f"{w5 * 1e3:.1f}", f"{c5 * 1e3:.1f}"]
        cells += [int(b1.sum()), f"{w1 * 1e3:.0f}", f"{c1 * 1e3:.0f}"]
        print("| " + " | ".join(map(str, cells)) + " |")
    b1c, w1c, c1c = timed(lambda: blocked_units(can, g1, MODEL, "exact", refine_stop_mm=6.0), 1)
    print(f"| exact, refine 6 mm | | | | {int(b1c.sum())} | {w1c * 1e3:.0f} | {c1c * 1e3:.0f} |")
    print(
        "\nDissertation fig 4.5 (QuickBASIC, 1990, 5° nodes): "
        + "; ".join(f"{k} {t} s / {n}" for k, (t, n) in FIG_4_5.items())
    )

    ref = sampled_blocked_units(can, g5, MODEL, per_axis=7, per_link=64)
    print(
        f"\nBrute force (7³ = 343 sampled configurations per unit, 129 points along the arm): "
        f"{int(ref.sum())} BLOCKED at 5°."
    )
    for m in METHODS:
        ours = blocked_units(can, g5, MODEL, m)
        print(
            f"- {m}: false CLEAR {int((ref & ~ours).sum())}, over-blocked "
            f"{100 * (ours & ~ref).sum() / ours.sum():.1f} % of its BLOCKED units"
        )

    fcl_b, fw, fc = timed(lambda: fcl_node_check(can, g5), 1)
    print(
        f"\npython-fcl node-by-node check of the same 5° grid: {int(fcl_b.sum())} BLOCKED nodes "
        f"(nodes only, not units) in {fw:.2f} s wall / {fc:.2f} s CPU; "
        f"exact units / fcl nodes CPU ratio: fcl is {fc / exact5_cpu:.0f}× slower. "
        f"Nodes fcl finds blocked but exact leaves CLEAR: {int((fcl_b & ~exact5).sum())}."
    )

    print(
        "\n## Shipped scenes at 5° (BLOCKED units; the dissertation's 2-D slice counts, "
        "figs 4.41 / 4.42)\n"
    )
    print("| position | object | dissertation | exact | slices | spheres | exact CPU ms |")
    print("|---|---|---|---|---|---|---|")
    rows = [
        (pos, name, ref_n)
        for pos, ns in FIG_4_41.items()
        for name, ref_n in zip(
            ("horizontal_cylinder", "matchbox_side", "matchbox_flat"), ns, strict=True
        )
    ]
    rows += [
        (pos, name, ref_n)
        for pos, ns in FIG_4_42.items()
        for name, ref_n in zip(("matchbox_end", "vertical_cylinder", "cube"), ns, strict=True)
    ]
    cpu = []
    for pos, name, ref_n in rows:
        path = SCENES / "fig4_6" / f"{pos.replace('.', '_')}_{name}.toml"
        obs = list(load_scene(path).obstacles)
        counts = {}
        for m in METHODS:
            b, _, c = timed(lambda m=m, obs=obs: blocked_units(obs, g5, MODEL, m), 1)
            counts[m] = int(b.sum())
            if m == "exact":
                cpu.append(c)
        cells = [pos, name, ref_n, counts["exact"], counts["slices"], counts["spheres"]]
        print("| " + " | ".join(map(str, cells)) + f" | {cpu[-1] * 1e3:.2f} |")
    median_ms, max_ms = statistics.median(cpu) * 1e3, max(cpu) * 1e3
    print(f"\nexact at 5°, per obstacle: median {median_ms:.2f} ms CPU, max {max_ms:.2f} ms")

    print("\n## Static environment (bench top) cached on disk\n")
    with tempfile.TemporaryDirectory() as tmp:
        for g in (g5, g1):
            _, w_first, _ = timed(lambda g=g: static_blocked(g, MODEL, cache_dir=Path(tmp)), 1)
            b, w_load, _ = timed(lambda g=g: static_blocked(g, MODEL, cache_dir=Path(tmp)), 5)
            print(
                f"- {g.step_deg:g}°: {int(b.sum())} BLOCKED; transform {w_first * 1e3:.1f} ms, "
                f"cached load {w_load * 1e3:.2f} ms (dissertation: up to three minutes, §4.10)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
