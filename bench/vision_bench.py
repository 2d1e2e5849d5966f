"""Vision benchmark: frame → obstacle list, and frame → BLOCKED transfer at the planner.

    .venv/bin/python bench/vision_bench.py [--repeat 30] [--methods exact,slices]

1. Recognition (fig 5.15): one sim-rendered frame of each obstacle of fig 5.15 through
   the whole pipeline (stretch, subtraction, median, threshold, array reduction, edges,
   features, template match, model), at 256 × 160 and 640 × 480; median of `--repeat`.
   The dissertation: 450–950 ms.
2. Total (fig 5.17): frame → recognition → Data Processor (cell.cspace.blocked_units, 5°
   grid, uncached: a new obstacle) → SOF/BLOCKED…/EOF over a real zenoh router on
   loopback, until the planner's subscriber holds the EOF.  The dissertation: 3.41–5.7 s.

Target: the whole chain inside one frame period at 30 frames/s (33 ms).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import socket
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cell.camera import CameraCalibration  # noqa: E402
from cell.cspace import warm_up  # noqa: E402
from cell.obstacles import Obstacle  # noqa: E402
from cell.scene import load_scene  # noqa: E402
from protocol.bus import Bus  # noqa: E402
from protocol.codes import Code  # noqa: E402
from protocol.transport.zenoh import ZenohTransport  # noqa: E402
from services.vision.app import VisionApp  # noqa: E402
from services.vision.config import DataConfig, VisionConfig  # noqa: E402
from services.vision.core import VisionCore, build_recogniser  # noqa: E402
from services.vision.dataproc import DataProcessor  # noqa: E402
from services.vision.sources import BusSource, CameraImage  # noqa: E402
from sim.camera import Camera  # noqa: E402

SCENES = Path(__file__).resolve().parents[1] / "scenes" / "fig4_6"
FIG_5_15_MS = {
    "beer can lying": 950,
    "beer can upright": 450,
    "matchbox flat": 920,
    "matchbox on its side": 910,
    "matchbox on end": 470,
    "cube": 750,
}
"""Fig 5.15: horizontal cylinder, vertical cylinder, horizontal polyhedra (max / min
area), vertical polyhedra, cube."""
FIG_5_17_S = {
    "beer can lying": (4.65, 4.91),
    "matchbox flat": (3.81, 4.8),
    "matchbox on its side": (3.41, 3.79),
    "matchbox on end": (3.48, 4.63),
    "beer can upright": (4.56, 5.7),
    "cube": (3.48, 4.63),
}
"""Fig 5.17 (a), (b): ranges over the reference positions (OCR'd columns, read as printed)."""
SCENE_FOR = {
    "beer can lying": "1_2_horizontal_cylinder.toml",
    "matchbox flat": "1_2_matchbox_flat.toml",
    "matchbox on its side": "1_2_matchbox_side.toml",
    "matchbox on end": "2_3_matchbox_end.toml",
    "beer can upright": "2_3_vertical_cylinder.toml",
    "cube": "2_3_cube.toml",
}


def obstacle(name: str) -> Obstacle:
    (o,) = load_scene(SCENES / SCENE_FOR[name]).obstacles
    return o


def calibrated(cfg: VisionConfig, camera: Camera) -> VisionCore:
    core = VisionCore(cfg, camera.calibration, build_recogniser(cfg))
    for i in range(cfg.camera.calibration_frames):
        core.process(camera.render([]), float(i))
    return core


def recognition_ms(name: str, width: int, height: int, repeat: int) -> tuple[float, str]:
    """Median time of VisionCore.process on a frame showing the obstacle, and its verdict."""
    cfg = VisionConfig()
    camera = Camera(CameraCalibration().for_resolution(width, height), seed=1)
    frame = camera.render([obstacle(name)])
    times, verdict = [], ""
    for i in range(repeat):
        core = calibrated(cfg, camera)  # fresh: nothing reported yet
        start = time.perf_counter()
        result = core.process(frame, 100.0 + i, now_s=0.0)
        times.append(time.perf_counter() - start)
        assert result is not None
        verdict = ",".join(d.name for d in result.detections)
    return 1e3 * statistics.median(times), verdict


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def total_s(names: list[str], method: str, repeat: int) -> dict[str, list[float]]:
    """Frame in → EOF at the planner, over zenoh, for each obstacle (uncached transform)."""
    cfg = dataclasses.replace(
        VisionConfig(),
        data=DataConfig(method=method),
        events=dataclasses.replace(VisionConfig().events, debounce_frames=1),
    )
    camera = Camera(seed=2)
    port = free_port()
    out: dict[str, list[float]] = {n: [] for n in names}
    ep = [f"tcp/127.0.0.1:{port}"]
    async with (
        ZenohTransport("router", listen=ep),
        ZenohTransport("client", connect=ep) as a,
        ZenohTransport("client", connect=ep) as b,
    ):
        vision, planner = Bus(a, party="vision"), Bus(b, party="planner")
        async with planner.subscribe(Code.END_OF_FILE, sender="vision", maxsize=64) as inbox:
            await vision.wait_matched("planner", Code.END_OF_FILE, 5.0)
            for name in names:
                frame = camera.render([obstacle(name)])
                for i in range(repeat):
                    core = calibrated(cfg, camera)
                    app = VisionApp(
                        cfg, vision, BusSource(cfg.camera, vision), core, DataProcessor(cfg.data)
                    )
                    await app.handle(CameraImage(camera.render([]), 50.0, 0))  # start-up all-clear
                    async with asyncio.timeout(10.0):
                        await anext(inbox)
                    start = time.perf_counter()
                    await app.handle(CameraImage(frame, 100.0 + i, i + 1))
                    async with asyncio.timeout(30.0):
                        await anext(inbox)
                    out[name].append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30, help="frames per recognition figure")
    parser.add_argument("--total-repeat", type=int, default=3, help="runs per total figure")
    parser.add_argument("--methods", default="exact,slices", help="Data Processor methods")
    args = parser.parse_args()
    names = list(FIG_5_15_MS)
    print(f"C-space kernel loaded (once per process) in {warm_up():.2f} s; not counted below.\n")

    print("Recognition: frame → obstacle list (fig 5.15), median ms")
    print(f"{'obstacle':22s} {'1990':>7s} {'256x160':>9s} {'640x480':>9s}  verdict")
    for name in names:
        small, v1 = recognition_ms(name, 256, 160, args.repeat)
        large, v2 = recognition_ms(name, 640, 480, args.repeat)
        ok = "ok" if v1 == name and v2 == name else f"MISNAMED {v1}/{v2}"
        print(f"{name:22s} {FIG_5_15_MS[name]:7d} {small:9.2f} {large:9.2f}  {ok}")

    for method in args.methods.split(","):
        figures = asyncio.run(total_s(names, method, args.total_repeat))
        print(
            f"\nTotal: frame → BLOCKED transfer at the planner (fig 5.17), 256x160, {method!r}, s"
        )
        print(f"{'obstacle':22s} {'1990':>11s} {'median':>8s} {'max':>8s}")
        for name in names:
            lo, hi = FIG_5_17_S[name]
            t = figures[name]
            print(f"{name:22s} {lo:5.2f}–{hi:<5.2f} {statistics.median(t):8.3f} {max(t):8.3f}")
    print("\nTarget: whole chain within one frame period at 30 frames/s = 33 ms.")


if __name__ == "__main__":
    main()
