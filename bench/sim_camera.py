"""Benchmark: how fast the simulated world runs, and what a camera frame costs.

Prints simulated seconds per wall second for the whole world (1 kHz physics with
collision truth, the scenario timeline, motor-current batches, and every camera frame
at 25 frames/s rendered), and the render time per frame at several resolutions, next
to the dissertation's figures (§5.2: 4–5 s to capture one 256 × 160 image after the
hardware modification, 20 s before; a video frame takes 20 ms).

    .venv/bin/python bench/sim_camera.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from cell.camera import CameraCalibration
from sim.camera import Camera, CameraNoise
from sim.daemon import FrameJob, SimWorld
from sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def world_speed(seconds: float, dacs: tuple[int, int, int]) -> tuple[float, int, int]:
    """Run the §6.6 demo scenario with the arm driven; (sim s per wall s, frames, contacts)."""
    sc = load_scenario(ROOT / "scenarios" / "demo_beer_can.toml")
    world = SimWorld(sc, rate_hz=1000.0)
    camera = Camera(sc.camera.calibration, sc.camera.noise, seed=sc.seed)
    world.plant.set_dacs(dacs)
    start = time.perf_counter()
    frames = 0
    while world.t_s < seconds - 1e-9:
        for item in world.advance(0.01):
            if isinstance(item, FrameJob):
                camera.render(item.obstacles, item.q_deg)
                frames += 1
    wall = time.perf_counter() - start
    return world.t_s / wall, frames, len(world.truth.contacts)


def render_ms(width: int, height: int, repeats: int = 50) -> float:
    """Median render time of one noisy frame with the beer can and the arm in view."""
    from cell.obstacles import Cylinder

    cam = Camera(CameraCalibration().for_resolution(width, height), CameraNoise(), seed=1)
    can = [Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0)]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        cam.render(can, (60.0, 30.0, 120.0))
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    args = parser.parse_args()
    print(
        "world: 1 kHz physics + collision truth + timeline + 25 frames/s rendered (demo_beer_can)"
    )
    for label, dacs in (
        ("arm at rest", (0x80, 0x80, 0x80)),
        ("base + shoulder driven", (0xC0, 0xB0, 0x80)),
    ):
        speed, frames, contacts = world_speed(args.seconds, dacs)
        print(
            f"  {label:<24} {speed:6.2f} simulated s per wall s"
            f"  ({frames} frames, {contacts} contacts)"
            f"   real time needs >= 1"
        )
    print("camera render, median per frame (noise, vignetting, can + arm, 4x anti-aliased mask):")
    for w, h in ((256, 160), (512, 320), (640, 480), (1024, 640)):
        print(
            f"  {w:>4} x {h:<4} {render_ms(w, h):7.2f} ms"
            "   (1990: 4-5 s per 256 x 160 capture; video frame 20 ms)"
        )


if __name__ == "__main__":
    main()
