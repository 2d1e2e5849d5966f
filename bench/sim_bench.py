"""Benchmark and figures of the simulated RM-501 plant (sim-plant).

Prints, next to the dissertation's numbers:

* simulated seconds per wall second at 1 kHz physics: the plant alone, with collision
  truth (beer can + bench), and with the overhead camera rendering 25 frames/s
  (`sim.camera.Camera`); lock-step G64 cycles through `PlantRegisterMap`;
* joint speeds at full drive (§8.7 average speeds);
* the §8.4i static test (figs 8.13–8.22: D2g against shoulder angle, each elbow angle);
* the §8.4ii base motion test (figs 8.26–8.27: base velocity against shoulder angle);
* the §8.7 path-time experiments with the §8.6 rules, run by a simple saturated
  proportional controller (via tolerance 80 counts, goal 4 counts, §3.7 / docs/ARCHITECTURE.md).

    .venv/bin/python bench/sim_bench.py [--quick] [--out bench/results/sim.md]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cell.obstacles import Cylinder
from protocol.g64.registers import ENCODER_ADDRESSES
from sim.params import CurrentSensorParams, JointRangeParams, PlantParams
from sim.plant import Plant, breakaway_currents_a, steady_velocity
from sim.registers import PlantRegisterMap
from sim.truth import CollisionTruth

CAN = Cylinder((0.0, 310.0), 66.0, 120.0, name="beer-can")  # §6.6, on the bench under the camera
QUIET = dataclasses.replace(
    PlantParams(),
    current=CurrentSensorParams(noise_a=0.0),
    joints=JointRangeParams(random_zero=False),
)


def sweep_plant(truth: CollisionTruth | None) -> Plant:
    """A plant sweeping the base back and forth over the camera's field with the shoulder moving."""
    plant = Plant(
        dataclasses.replace(PlantParams(), start_deg=(20.0, 10.0, 150.0)), seed=1, truth=truth
    )
    plant.set_dacs((0xD0, 0x98, 0x80))
    return plant


def speed(seconds: float, truth: bool, camera_fps: float | None) -> tuple[float, float, int]:
    """Simulate `seconds`; (sim s per wall s, sim s per CPU s of this process, exact checks).

    CPU time is what an otherwise idle machine would give: the shared machine is often
    loaded far beyond its two cores by the other engineers' test runs.
    """
    collision = CollisionTruth([CAN]) if truth else None
    plant = sweep_plant(collision)
    cam = None
    if camera_fps:
        from sim.camera import Camera

        cam = Camera(seed=1)
    frame_s = 1.0 / camera_fps if camera_fps else math.inf
    next_frame = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    while plant.t_s < seconds - 1e-9:
        if plant.t_s >= next_frame and cam is not None:
            cam.render([CAN], plant.q_deg)
            next_frame += frame_s
        plant.step(0.001)
        if plant.q_deg[0] > 140.0 or plant.q_deg[0] < 0.0:  # turn round inside the range
            d = plant.dacs
            plant.set_dacs((0x100 - d[0], 0x100 - d[1], d[2]))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return seconds / wall, seconds / cpu, collision.exact_evaluations if collision else 0


async def lockstep_cycles(n: int) -> tuple[float, float]:
    """G64 exchange cycles per wall second and per CPU second, in lock-step at 10 ms per cycle."""
    regmap = PlantRegisterMap(sweep_plant(None), lockstep_dt_s=0.01)
    addresses = [a for pair in ENCODER_ADDRESSES for a in pair]
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        await regmap.exchange({0xAF404: 0xB0}, addresses)
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def full_drive_speeds() -> list[float]:
    """Each joint alone at DAC 0xFF from mid-range, others held: °/s after 0.4 s."""
    out = []
    for joint in range(3):
        out.append(
            steady_velocity(QUIET, (0.0, 30.0, 135.0), joint, 0xFF, run_s=0.6, window_s=0.2)[0]
        )
    return out


def drive_path(
    params: PlantParams, path_deg: Sequence[Sequence[float]], period_s: float = 0.01
) -> float:
    """Time for a simple servo to pass each via point (80 counts) and settle at the goal (4 counts).

    PD on encoder counts with a friction feed-forward of a few DAC bits, saturated at
    full drive: a stand-in for the controller's phase-plane tables, used only to compare
    paths with each other as §8.7 did.
    """
    plant = Plant(dataclasses.replace(params, start_deg=tuple(path_deg[0])), seed=None)
    cpd = np.asarray(params.joints.counts_per_deg, dtype=np.float64)
    kp_per_count, kd_per_deg_s, breakaway = 0.5, 0.8, 20.0
    for k, target in enumerate(path_deg[1:], start=1):
        final = k == len(path_deg) - 1
        tolerance = 4 if final else 80
        target_counts = np.asarray(target) * cpd
        while True:
            error = target_counts - np.asarray(plant.q_deg) * cpd
            qd = np.asarray(plant.qd_deg_s)
            if np.all(np.abs(error) <= tolerance) and (not final or np.all(np.abs(qd) < 2.0)):
                break
            if final:
                u = (
                    kp_per_count * error
                    - kd_per_deg_s * qd
                    + breakaway * np.sign(error) * (np.abs(error) > tolerance)
                )
            else:
                u = (
                    np.sign(error) * 127.0 * (np.abs(error) > tolerance)
                )  # full drive through via points
            drive = np.clip(np.rint(u), -128, 127).astype(int)
            plant.set_dacs(tuple(int(0x80 + d) for d in drive))
            plant.step(period_s)
            if plant.t_s > 30.0:
                return math.nan
    return plant.t_s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seconds and configurations")
    parser.add_argument(
        "--out", type=Path, default=None, help="also write the report (markdown) here"
    )
    args = parser.parse_args()
    seconds = 2.0 if args.quick else 10.0
    lines: list[str] = []

    def emit(text: str = "") -> None:
        print(text, flush=True)
        lines.append(text)

    load = os.getloadavg()[0]
    emit("# sim-plant: figures")
    emit()
    emit(
        f"`.venv/bin/python bench/sim_bench.py` on the shared 2-core machine, load average"
        f" {load:.1f} at the start"
    )
    emit("(other engineers' tests running: speeds scale roughly with 2 / load when it exceeds 2).")
    emit()
    emit("## Speed: simulated seconds per second (1 kHz physics)")
    emit()
    emit("| what | per CPU second (idle machine) | per wall second (as loaded) | needed |")
    emit("|---|---|---|---|")
    wall, cpu, _ = speed(seconds, truth=False, camera_fps=None)
    emit(f"| plant alone, base and shoulder driven | {cpu:.1f} | {wall:.1f} | 1.0 (real time) |")
    wall, cpu, exact = speed(seconds, truth=True, camera_fps=None)
    emit(
        f"| + collision truth (beer can + bench, {exact} exact checks in {seconds:.0f} s)"
        f" | {cpu:.1f} | {wall:.1f} | 1.0 |"
    )
    wall, cpu, _ = speed(seconds, truth=True, camera_fps=25.0)
    emit(
        f"| + camera 256 × 160 at 25 frames/s (sim.camera.Camera) | {cpu:.1f} | {wall:.1f} | 1.0 |"
    )
    wall, cpu = asyncio.run(lockstep_cycles(200 if args.quick else 1000))
    emit(
        f"| lock-step G64 cycles (10 ms each) via PlantRegisterMap, cycles/s"
        f" | {cpu:.0f} ({cpu * 0.01:.1f} sim s/s) | {wall:.0f} ({wall * 0.01:.1f} sim s/s) | — |"
    )
    emit()

    emit("## Joint speeds at full drive (DAC 0xFF, other joints held)")
    emit()
    v = full_drive_speeds()
    emit("| joint | ours °/s | dissertation |")
    emit("|---|---|---|")
    emit(f"| base | {v[0]:.0f} | §8.7: 280° in 4.14–4.44 s with accelerations (≥ 63 °/s average) |")
    emit(f"| shoulder | {v[1]:.0f} | §8.7: 100° in 1.74–1.94 s (≥ 52 °/s average) |")
    emit(f"| elbow | {v[2]:.0f} | — |")
    emit()

    emit("## §8.4i static test (figs 8.13–8.22): shoulder gravity effect D2g in mA")
    emit()
    elbows = (90.0, 135.0, 180.0) if args.quick else tuple(np.arange(90.0, 181.0, 10.0))
    shoulders = tuple(np.arange(0.0, 101.0, 20.0 if args.quick else 10.0))
    emit("| elbow \\ shoulder | " + " | ".join(f"{s:.0f}°" for s in shoulders) + " | Fs mA |")
    emit("|---" * (len(shoulders) + 2) + "|")
    for e in elbows:
        row = [breakaway_currents_a(QUIET, (0.0, s, e), joint=1) for s in shoulders]
        d2g = [(up + dn) / 2 * 1000 for up, dn in row]
        fs = np.mean([(up - dn) / 2 * 1000 for up, dn in row])
        emit(f"| {e:.0f}° | " + " | ".join(f"{x:.0f}" for x in d2g) + f" | {fs:.0f} |")
    emit()
    emit("Shape as in §8.6a(i): minima near θ2 = 0 (spring) and 90°, maximum at 40–50°; below 45°")
    emit("the spring (C·cos 2θ2, C = 9 N·m) cancels most of B·cos θ2 + A·cos(θ2+θ3−180°).")
    emit("Resolution is one DAC bit, 23 mA, as for the dissertation's 1-bit increments.")
    emit()

    emit("## §8.4ii base motion test (figs 8.26–8.27): base velocity at DAC 0xB0, °/s")
    emit()
    shoulders = (0.0, 30.0, 60.0, 90.0) if args.quick else (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
    emit("| elbow \\ shoulder | " + " | ".join(f"{s:.0f}°" for s in shoulders) + " |")
    emit("|---" * (len(shoulders) + 1) + "|")
    for e in (90.0, 180.0):
        row = [steady_velocity(QUIET, (-60.0, s, e), joint=0, code=0xB0)[0] for s in shoulders]
        emit(
            f"| {e:.0f}° (fig {'8.26' if e == 90 else '8.27'}) | "
            + " | ".join(f"{x:.1f}" for x in row)
            + " |"
        )
    emit()
    emit("As in §8.6a(ii): the base slows as the arm goes vertical, most with the elbow straight,")
    emit("because the motor tail is no longer balanced and loads the base gearbox.")
    emit()

    emit(
        "## §8.7 path times with the §8.6 rules"
        " (simple PD servo at 100 Hz, full drive between via points)"
    )
    emit()
    emit("| test | path | ours s | dissertation s |")
    emit("|---|---|---|---|")
    t_a = drive_path(QUIET, [(140, 0, 180), (0, 90, 180), (-140, 0, 180)])
    t_b = drive_path(QUIET, [(140, 0, 180), (0, 0, 180), (-140, 0, 180)])
    emit(f"| (i) base friction | [140,0,180] → via [0,90,180] → [−140,0,180] | {t_a:.2f} | 4.44 |")
    emit(
        f"| | same, via [0,0,180] (rule i) | {t_b:.2f} ({(t_a - t_b) / t_a:.1%} saved)"
        " | 4.14 (6.8 % saved) |"
    )
    t_c = drive_path(QUIET, [(0, -10, 180), (0, 90, 180)])
    rule = (
        0.0,
        -10.0 + 100.0 / 2,
        180.0 - 100.0 / 6,
    )  # §8.7 code: shoulder + diff/2, elbow − diff/6
    t_d = drive_path(QUIET, [(0, -10, 180), rule, (0, 90, 180)])
    t_e = drive_path(QUIET, [(0, -10, 180), (0, 50, 90), (0, 90, 180)])
    emit(f"| (ii) gravity | shoulder −10° → 90°, elbow 180° | {t_c:.2f} | 1.94 |")
    emit(
        f"| | via [0,40,163.3] (the §8.7 adaption code, rule ii) | {t_d:.2f}"
        f" ({(t_c - t_d) / t_c:.1%} saved) | 1.74 (10 % saved) |"
    )
    emit(
        f"| | via [0,50,90] (elbow fully in: the text read literally) | {t_e:.2f}"
        f" ({(t_e - t_c) / t_c:.0%} slower) | — |"
    )
    emit()
    emit(
        "Rule (i) saves time here as in §8.7 (less base friction with the arm horizontal). For rule"
    )
    emit(
        "(ii) the code's small elbow excursion saves a little; folding the elbow all the way to 90°"
    )
    emit("costs more elbow travel than the lighter gravity load gains with these motors.")
    emit()
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
