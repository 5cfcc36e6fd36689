"""A VideoCapture source (here a ``file:``, MJPG in AVI, as a V4L2 MJPG device delivers it)
is recorded through the driver's tap, one encoded image per frame, and replay's decoder
gives back the frames the driver published."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import CameraDriver, CameraOptions
from edge.config import Mount, SensorSpec
from edge.messages import ImageFrame
from tests.camera_stream import collect


def write_video(path: Path, n: int) -> None:
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert out.isOpened()
    yy, xx = np.mgrid[0:48, 0:64]
    for k in range(n):
        img = np.dstack([xx * 3 + k * 5, yy * 4, np.full_like(xx, 20 * k)])  # smooth
        out.write(img.astype(np.uint8))
    out.release()


@pytest.mark.parametrize("mode", ["visual", "thermal8"])
def test_a_video_file_is_recorded_and_replays_close_to_live(
        tmp_path: Path, mode: str, caplog: pytest.LogCaptureFixture) -> None:
    video = tmp_path / "cam.avi"
    write_video(video, 8)
    drv = CameraDriver(SensorSpec("cam", "camera", Mount(), CameraOptions(
        file=str(video), mode=mode, record_jpeg_quality=95)))
    raw: list[tuple[str, bytes, int]] = []
    drv.tap = lambda name, stream, payload, t: raw.append((stream, payload, t))
    with caplog.at_level(logging.INFO, logger="drivers.camera"):
        live: list[ImageFrame] = asyncio.run(collect(drv, 5))
    assert any("as JPEG quality 95" in r.getMessage() for r in caplog.records)
    assert {s for s, _, _ in raw} == {"frames"}
    assert all(p.startswith(b"\xff\xd8") for _, p, _ in raw)  # JPEG payloads
    replayed = {m.t_ns: m for s, p, t in raw for m in drv.make_decoder().feed(s, p, t)}
    # a file reads faster than the loop takes frames, so some recorded frames were dropped
    # as lagging before publication: match by time, not by position
    assert set(replayed) >= {a.t_ns for a in live}
    for a in live:
        b = replayed[a.t_ns]
        assert (b.encoding, b.image.shape) == (a.encoding, a.image.shape)
        err = np.abs(a.image.astype(int) - b.image.astype(int))
        assert err.mean() < 2.0
        assert np.percentile(err, 99) < 12


def test_thermal16_frames_are_recorded_as_16_bit_png_exactly(tmp_path: Path) -> None:
    drv = CameraDriver(SensorSpec("ir", "camera", Mount(), CameraOptions(
        file=str(tmp_path / "none.avi"), mode="thermal16")))
    counts = (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) * 7 + 28_000)
    payload = drv._record_payload(counts)
    assert payload is not None
    assert payload.startswith(b"\x89PNG")
    (frame,) = drv.make_decoder().feed("frames", payload, 1_700_000_000 * 10**9)
    assert frame.image.dtype == np.uint16
    assert np.array_equal(frame.image, counts)
    raw_y16 = np.ascontiguousarray(counts).view(np.uint8).reshape(48, 64, 2)  # as V4L2 gives
    (again,) = drv.make_decoder().feed("frames", drv._record_payload(raw_y16), 1)
    assert np.array_equal(again.image, counts)
