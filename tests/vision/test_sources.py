"""Frame sources: bus Frame decoding, a folder of images, cv2.VideoCapture on a video file."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from protocol.messages import Frame
from services.vision.config import CameraConfig
from services.vision.pipeline import FrameError
from services.vision.sources import CaptureSource, FolderSource, decode_frame
from tests.vision.helpers import drawn_bench, save_png


def frame(**changes: object) -> Frame:
    img = drawn_bench()
    base = Frame(seq=1, t=5.0, width=256, height=160, encoding="gray8", data=img.tobytes())
    return dataclasses.replace(base, **changes)


def test_decode_gray8_and_png() -> None:
    img = drawn_bench()
    assert np.array_equal(decode_frame(frame()), img)
    ok, png = cv2.imencode(".png", img)
    assert ok
    assert np.array_equal(decode_frame(frame(encoding="png", data=png.tobytes())), img)


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"width": 100}, "wrong-size"),
        ({"data": b"\x01" * 10}, "wrong-size"),
        ({"encoding": "png", "data": b"\x89PNG garbage"}, "unreadable"),
        ({"encoding": "yuv"}, "bad-encoding"),
    ],
)
def test_bad_frames_are_frame_errors(changes: dict, reason: str) -> None:
    with pytest.raises(FrameError) as err:
        decode_frame(frame(**changes))
    assert err.value.reason == reason


async def test_folder_source_skips_unreadable_images(tmp_path: Path) -> None:
    save_png(tmp_path / "a.png", drawn_bench())
    (tmp_path / "b.png").write_bytes(b"this is not a png")
    save_png(tmp_path / "c.png", drawn_bench(level=150))
    (tmp_path / "notes.txt").write_text("ignored: not an image suffix")
    source = FolderSource(CameraConfig(url=f"dir:{tmp_path}", folder_period_s=0.001))
    async with asyncio.timeout(5.0):
        shots = [shot async for shot in source.frames()]
    assert [s.seq for s in shots] == [1, 2]
    assert source.stats["unreadable"] == 1
    assert shots[1].image.mean() < shots[0].image.mean()


def test_folder_source_needs_a_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        FolderSource(CameraConfig(url=f"dir:{tmp_path / 'missing'}")).paths()


async def test_video_file_source_reopens_when_it_stops(tmp_path: Path) -> None:
    path = tmp_path / "bench.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (256, 160))
    assert writer.isOpened()
    for level in (120, 160, 200):
        writer.write(cv2.cvtColor(drawn_bench(level=level), cv2.COLOR_GRAY2BGR))
    writer.release()
    source = CaptureSource(CameraConfig(url=str(path), retry_s=0.01))
    shots = []
    async with asyncio.timeout(10.0), contextlib.aclosing(source.frames()) as frames:
        async for shot in frames:
            shots.append(shot)
            if len(shots) == 5:
                break
    assert all(s.image.shape == (160, 256) for s in shots)
    assert source.stats["camera-stopped"] == 1  # after frame 3; reopened from the start
    means = [round(float(s.image.mean()) / 10) for s in shots]
    assert means[:2] == means[3:5]


async def test_an_unavailable_camera_is_retried(tmp_path: Path) -> None:
    source = CaptureSource(CameraConfig(url=str(tmp_path / "nothing.avi"), retry_s=0.02))
    with pytest.raises(TimeoutError):
        async with asyncio.timeout(0.5):
            async for _ in source.frames():
                pass
    assert source.stats["camera-unavailable"] >= 2
