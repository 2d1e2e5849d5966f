"""Where frames come from: the sim over the bus, any cv2.VideoCapture source, a folder.

    --camera bus          Frame messages sim → vision (default; what `workcell sim` sends)
    --camera 0            a camera device index
    --camera FILE|URL     anything cv2.VideoCapture opens: a video file, rtsp://, http://
    --camera dir:PATH     the images of a folder in name order (png, jpg, bmp, tif, pgm)

Every source is an async iterator of `CameraImage`.  Blocking OpenCV calls (open, read,
imread, imdecode) run in worker threads.  Bad input never ends a source: an unreadable
image, an undecodable frame or a camera that stops is logged, counted in `stats` and
skipped; a stopped VideoCapture is reopened after `retry_s`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import AsyncGenerator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from protocol.bus import Bus
from protocol.codes import Code
from protocol.messages import Frame
from services.vision.config import BUS_SOURCE, CameraConfig
from services.vision.pipeline import FrameError, Image, as_gray

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
FOLDER_PREFIX = "dir:"


@dataclass(frozen=True, slots=True)
class CameraImage:
    """One grey frame and when it was taken (Frame.t for the sim, the wall clock otherwise)."""

    image: Image
    t: float
    seq: int


def decode_frame(frame: Frame) -> Image:
    """A Frame message's pixels as a (height, width) grey image.

    Raises:
        FrameError: "wrong-size" when the bytes do not fill width × height, "unreadable"
            for an undecodable PNG, "bad-encoding" for an unknown encoding.
    """
    if frame.encoding == "gray8":
        if frame.width <= 0 or frame.height <= 0 or len(frame.data) != frame.width * frame.height:
            raise FrameError(
                "wrong-size",
                f"frame {frame.seq}: {len(frame.data)} bytes for {frame.width}x{frame.height}",
            )
        return np.frombuffer(frame.data, dtype=np.uint8).reshape(frame.height, frame.width).copy()
    if frame.encoding == "png":
        try:
            img = cv2.imdecode(np.frombuffer(frame.data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        except cv2.error:  # e.g. an empty buffer: OpenCV asserts instead of returning None
            img = None
        if img is None:
            raise FrameError("unreadable", f"frame {frame.seq}: PNG data does not decode")
        return as_gray(img)
    raise FrameError("bad-encoding", f"frame {frame.seq}: unknown encoding {frame.encoding!r}")


def read_image(path: Path) -> Image:
    """cv2.imread as grey.

    Raises:
        FrameError: "unreadable" (missing file, not an image).
    """
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FrameError("unreadable", f"{path} is not a readable image")
    return as_gray(img)


class Source:
    """Base: counters and the per-source async iterator."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self.stats: Counter[str] = Counter()

    def reject(self, reason: str, detail: object) -> None:
        """Log and count one unusable input."""
        self.stats[reason] += 1
        log.warning("camera: %s (%s so far): %s", reason, self.stats[reason], detail)

    def frames(self) -> AsyncGenerator[CameraImage, None]:
        """The frames, until the source ends (a folder played once) or the task is cancelled."""
        raise NotImplementedError


class BusSource(Source):
    """Frame messages from the sim; a silence longer than `stall_s` is a stopped camera."""

    def __init__(self, cfg: CameraConfig, bus: Bus) -> None:
        super().__init__(cfg)
        self.bus = bus

    async def frames(self) -> AsyncGenerator[CameraImage, None]:
        async with self.bus.subscribe(Code.FRAME, latest_only=True, maxsize=2) as envelopes:
            it = aiter(envelopes)
            while True:
                try:
                    async with asyncio.timeout(self.cfg.stall_s):
                        env = await anext(it)
                except TimeoutError:
                    self.reject("camera-stalled", f"no frame for {self.cfg.stall_s:g} s")
                    continue
                except StopAsyncIteration:
                    log.warning("camera: the bus subscription ended (every link closed)")
                    return
                msg = env.message
                if not isinstance(msg, Frame):
                    continue
                try:
                    image = await asyncio.to_thread(decode_frame, msg)
                except FrameError as err:
                    self.reject(err.reason, err)
                    continue
                yield CameraImage(image=image, t=msg.t, seq=msg.seq)


class CaptureSource(Source):
    """cv2.VideoCapture on a device index, a file or a stream URL; reopened when it stops."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__(cfg)
        self.target: int | str = int(cfg.url) if cfg.url.isdigit() else cfg.url

    def _open(self) -> cv2.VideoCapture | None:
        cap = cv2.VideoCapture(self.target)
        if cap.isOpened():
            return cap
        cap.release()
        return None

    async def frames(self) -> AsyncGenerator[CameraImage, None]:
        seq = 0
        while True:
            cap = await asyncio.to_thread(self._open)
            if cap is None:
                self.reject("camera-unavailable", f"cannot open {self.target!r}")
                await asyncio.sleep(self.cfg.retry_s)
                continue
            try:
                while True:
                    ok, img = await asyncio.to_thread(cap.read)
                    if not ok or img is None:
                        self.reject("camera-stopped", f"{self.target!r} returned no frame")
                        break
                    seq += 1
                    yield CameraImage(image=as_gray(img), t=time.time(), seq=seq)
            finally:
                await asyncio.to_thread(cap.release)
            await asyncio.sleep(self.cfg.retry_s)


class FolderSource(Source):
    """The images of a folder in name order, one every `folder_period_s`."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__(cfg)
        self.folder = Path(cfg.url[len(FOLDER_PREFIX) :])

    def paths(self) -> list[Path]:
        """The folder's image files, sorted by name."""
        if not self.folder.is_dir():
            raise FileNotFoundError(f"camera folder {self.folder} does not exist")
        return sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    async def frames(self) -> AsyncGenerator[CameraImage, None]:
        seq = 0
        while True:
            for path in self.paths():
                try:
                    image = await asyncio.to_thread(read_image, path)
                except FrameError as err:
                    self.reject(err.reason, err)
                    continue
                seq += 1
                yield CameraImage(image=image, t=time.time(), seq=seq)
                await asyncio.sleep(self.cfg.folder_period_s)
            if not self.cfg.folder_loop:
                log.info("camera: folder %s played once; no more frames", self.folder)
                return


def open_source(cfg: CameraConfig, bus: Bus) -> Source:
    """The source `cfg.url` names (see the module docstring)."""
    if cfg.url == BUS_SOURCE:
        return BusSource(cfg, bus)
    if cfg.url.startswith(FOLDER_PREFIX):
        return FolderSource(cfg)
    return CaptureSource(cfg)
