"""`workcell vision` (the daemon), `workcell vision learn NAME` and `workcell detect IMAGE`.

    workcell vision [--config FILE] [--camera URL] [--reference EMPTY.png] [--print-config]
                    [bus options]
    workcell vision learn NAME [--image FILE | --camera URL] [--shape cylinder|lying-cylinder|box]
                               [--height-mm H] [--reference EMPTY.png] [--templates FILE]
                               [bus options, for --camera bus]
    workcell detect IMAGE [--json] [--reference EMPTY.png] [--templates FILE]

Exit codes: 0 ok, 1 nothing usable found (detect: never; learn: not exactly one object),
2 bad input (unreadable image, bad config, bad arguments).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import cv2

from protocol.runtime import add_bus_arguments, bus_config_from_args, configure_logging, open_bus
from protocol.tomlconfig import add_print_config_argument
from services.vision.app import build_core, run
from services.vision.config import BUS_SOURCE, VisionConfig, config_toml, load_config
from services.vision.core import detect_image
from services.vision.pipeline import FrameError, Image, as_gray
from services.vision.sources import FOLDER_PREFIX, BusSource, FolderSource, read_image
from services.vision.templates import SHAPES, Recogniser, Template, append_template
from services.vision.tracker import Detection

log = logging.getLogger(__name__)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="vision TOML (default: built-in defaults)")
    parser.add_argument("--templates", type=Path, help="template file (default: the shipped one)")
    parser.add_argument("--reference", type=Path, help="an image of the empty bench")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")


def _config(args: argparse.Namespace) -> VisionConfig:
    cfg = load_config(args.config)
    if args.templates is not None:
        cfg = dataclasses.replace(
            cfg, recognition=dataclasses.replace(cfg.recognition, templates_file=args.templates)
        )
    return cfg


def detection_json(d: Detection) -> dict[str, Any]:
    """One object as `detect --json` prints it (inf becomes null: JSON has no infinity)."""
    model = {k: v for k, v in dataclasses.asdict(d.model).items() if k != "name"}
    model["type"] = type(d.model).__name__
    return {
        "name": d.name,
        "centre_mm": [round(d.centre_mm[0], 2), round(d.centre_mm[1], 2)],
        "error": None if math.isinf(d.error) else round(d.error, 4),
        "features": {k: round(v, 4) for k, v in d.region.features.as_dict().items()},
        "bbox_px": list(d.region.bbox_px),
        "model": {
            k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in model.items()
        },
    }


def _pose(text: str) -> tuple[float, float, float]:
    """`t1,t2,t3` in degrees; ValueError (a clear message) otherwise."""
    try:
        t1, t2, t3 = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--pose must be three angles t1,t2,t3 in degrees, got {text!r}") from None
    return (t1, t2, t3)


def _detect_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="workcell detect", description="detect obstacles in one image"
    )
    parser.add_argument("image", type=Path)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--pose",
        metavar="T1,T2,T3",
        help="the arm's joint angles (deg) in the image: mask its silhouette out",
    )
    _common(parser)
    args = parser.parse_args(argv)
    configure_logging(args.verbose - 1)
    try:
        cfg = _config(args)
        pose = None if args.pose is None else _pose(args.pose)
        image = read_image(args.image)
        reference = None if args.reference is None else read_image(args.reference)
        detections, took_s = detect_image(image, cfg, reference, arm_deg=pose)
    except (FrameError, ValueError, OSError) as err:
        print(f"workcell detect: {err}", file=sys.stderr)
        return 2
    if args.json:
        out = {
            "objects": [detection_json(d) for d in detections],
            "time_ms": round(1e3 * took_s, 3),
        }
        print(json.dumps(out))
        return 0
    for i, d in enumerate(detections, 1):
        f = d.region.features
        print(
            f"{i}: {d.name} at X = {d.centre_mm[0]:.1f} mm, Y = {d.centre_mm[1]:.1f} mm, "
            f"error {100 * d.error:.1f} %; area {f.area_mm2:.0f} mm², "
            f"perimeter {f.perimeter_mm:.1f} mm, "
            f"diameter {f.diameter_mm:.1f} mm, compactness {f.compactness:.2f}, "
            f"thinness {f.thinness_per_mm:.4f} /mm"
        )
    print(f"{len(detections)} object(s) in {1e3 * took_s:.1f} ms")
    return 0


async def _grab_from_bus(cfg: VisionConfig, wait_s: float) -> Image:
    """The next Frame the sim sends to vision."""
    async with open_bus(cfg.bus, "vision") as bus:
        frames = BusSource(cfg.camera, bus).frames()
        try:
            async with asyncio.timeout(wait_s), contextlib.aclosing(frames):
                return (await anext(frames)).image
        except (TimeoutError, StopAsyncIteration):
            raise FrameError("camera-stalled", f"no frame on the bus within {wait_s:g} s") from None


def _grab(url: str, cfg: VisionConfig) -> Image:
    """One frame from the bus, a VideoCapture source or the first image of a `dir:` folder."""
    if url == BUS_SOURCE:
        return asyncio.run(_grab_from_bus(cfg, wait_s=10.0))
    if url.startswith(FOLDER_PREFIX):
        paths = FolderSource(dataclasses.replace(VisionConfig().camera, url=url)).paths()
        if not paths:
            raise FrameError("unreadable", f"{url}: no images")
        return read_image(paths[0])
    cap = cv2.VideoCapture(int(url) if url.isdigit() else url)
    try:
        ok, img = cap.read()
    finally:
        cap.release()
    if not ok or img is None:
        raise FrameError("camera-stopped", f"{url} gave no frame")
    return as_gray(img)


def learned_template(name: str, d: Detection, shape: str, height_mm: float | None) -> Template:
    """A template from one measured object: its features as measured, its size from its outline."""
    r = d.region
    length, width = r.rect_mm[2], r.rect_mm[3]
    if shape == "cylinder":
        dims = {"diameter_mm": 2.0 * r.circle_mm[2], "height_mm": height_mm or math.inf}
    elif shape == "lying-cylinder":
        dims = {"diameter_mm": width, "length_mm": length}
    else:
        if height_mm is None:
            raise ValueError("a box template needs --height-mm")
        dims = {"length_mm": length, "width_mm": width, "height_mm": height_mm}
    return Template(name=name, shape=shape, features=r.features, **dims)


def _learn_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="workcell vision learn", description="append a template from the object in view"
    )
    parser.add_argument("name")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", type=Path, help="an image file")
    src.add_argument(
        "--camera", help="bus (the sim's frames), a device index, a file or URL, or dir:PATH"
    )
    parser.add_argument("--shape", choices=SHAPES, default="cylinder")
    parser.add_argument(
        "--height-mm", type=float, help="vertical size (box: required; cylinder: default inf)"
    )
    _common(parser)
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args.verbose - 1)
    try:
        cfg = _config(args)
        cfg = dataclasses.replace(cfg, bus=bus_config_from_args(args))
        image = read_image(args.image) if args.image is not None else _grab(args.camera, cfg)
        reference = None if args.reference is None else read_image(args.reference)
        # A new template file starts with no templates.
        known = None if cfg.recognition.templates_path.exists() else Recogniser([])
        detections, _ = detect_image(image, cfg, reference, known)
        if len(detections) != 1:
            print(
                f"workcell vision learn: need exactly one object in view, found {len(detections)}",
                file=sys.stderr,
            )
            return 1
        template = learned_template(args.name, detections[0], args.shape, args.height_mm)
        append_template(cfg.recognition.templates_path, template)
    except (FrameError, ValueError, OSError) as err:
        print(f"workcell vision learn: {err}", file=sys.stderr)
        return 2
    print(f"appended template {template.name!r} to {cfg.recognition.templates_path}:")
    print(template.to_toml(), end="")
    return 0


def _daemon_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="workcell vision", description="run the vision daemon")
    parser.add_argument(
        "--camera", help="bus (default), a device index, a file or URL, or dir:PATH"
    )
    parser.add_argument("--width", type=int, help="frame width in pixels (default 256)")
    parser.add_argument("--height", type=int, help="frame height in pixels (default 160)")
    _common(parser)
    add_print_config_argument(parser)
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    try:
        cfg = _config(args)
        camera = {
            k: v
            for k, v in (
                ("url", args.camera),
                ("width_px", args.width),
                ("height_px", args.height),
                ("reference_file", args.reference),
            )
            if v is not None
        }
        camera_cfg = dataclasses.replace(cfg.camera, **camera)
        cfg = dataclasses.replace(cfg, camera=camera_cfg, bus=bus_config_from_args(args))
        if args.print_config:
            print(config_toml(cfg), end="")
            return 0
        core = build_core(cfg)
    except (ValueError, OSError) as err:
        print(f"workcell vision: {err}", file=sys.stderr)
        return 2
    asyncio.run(run(cfg, core))
    return 0


def main(argv: list[str]) -> int:
    """Entry point for `workcell vision …` and `workcell detect …` (argv[0] is the command)."""
    command, rest = argv[0], argv[1:]
    if command == "detect":
        return _detect_main(rest)
    if rest[:1] == ["learn"]:
        return _learn_main(rest[1:])
    return _daemon_main(rest)
