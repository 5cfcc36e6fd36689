"""X-Timestamp headers in the forms real servers send, through the real driver over loopback:
mjpg-streamer's output_http and the ESP32 camera web server send ``<seconds>.<microseconds>``
("%d.%06d"); others integer seconds, ms, us or ns."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np

from drivers.camera import CameraDriver, CameraOptions
from edge.config import Mount, SensorSpec
from edge.messages import TimeQuality
from tests.camera_stream import PartServer, collect, jpeg

NS = 1_000_000_000


def test_header_times_in_every_form_are_read_and_replay_the_same() -> None:
    server = PartServer()
    drv = CameraDriver(SensorSpec("cam", "camera", Mount(), CameraOptions(
        url=server.url, timestamps="header", stall_s=3.0)))
    raw: list[tuple[str, bytes, int]] = []
    drv.tap = lambda name, stream, payload, t: raw.append((stream, payload, t))
    t0 = (time.time_ns() - NS // 2) // 1000 * 1000  # whole microseconds
    s, us = divmod(t0 // 1000, 1_000_000)
    forms = [f"{s}.{us:06d}", f"{s}", f"{t0 // 10**6}", f"{t0 // 1000}", f"{t0}"]
    want = [t0, s * NS, t0 // 10**6 * 10**6, t0, t0]
    img = jpeg(np.full((30, 40, 3), 90, np.uint8))

    def send() -> None:
        server.wait_client()
        for v in forms:
            server.send(img, headers={"X-Timestamp": v})
            time.sleep(0.01)  # paced like a camera: the driver drops batches it lags behind

    threading.Thread(target=send, daemon=True).start()
    try:
        frames = asyncio.run(collect(drv, len(forms)))
    finally:
        server.close()
    assert [f.t_ns for f in frames] == want
    assert all(f.time_quality == TimeQuality.SENSOR for f in frames)
    assert drv.counters["bad_header_stamps"] == 0
    dec = drv.make_decoder()
    again = [m for stream, payload, t in raw for m in dec.feed(stream, payload, t)]
    assert [m.t_ns for m in again] == want  # type: ignore[attr-defined]
