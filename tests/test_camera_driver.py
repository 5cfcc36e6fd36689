"""The real camera driver reading the simulated camera's MJPEG stream over loopback HTTP (the
driver against its own tiny test server: tests/test_camera_http.py)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from drivers.camera import CameraDriver, CameraOptions, ImageFrame
from edge.config import Mount, SensorSpec
from edge.errors import DeviceOpenError
from edge.messages import TimeQuality
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.runner import parse_scenario
from simulators.world import World
from tests.camera_stream import collect


def make_sim(**opts: object) -> CameraSim:
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
        {"id": "q", "class": "ship", "position": {"north": 60.0, "east": 0.0}}]})
    clock = SimClock(speed=1.0)
    spec = SimDeviceSpec("cam", "camera", Mount(z=-3.0), None,
                         CameraSimOptions(width=160, height=120, fx=150, fy=150, fps=20, **opts))
    return CameraSim(spec, World(scen, clock.start_ns), clock)


def driver(url: str, **opts: object) -> CameraDriver:
    return CameraDriver(SensorSpec("cam", "camera", Mount(), CameraOptions(url=url, **opts)))



def test_driver_reads_the_simulated_stream() -> None:
    async def main() -> None:
        sim = make_sim()
        st = asyncio.create_task(sim.run())
        try:
            drv = driver(sim.url, stall_s=2.0)
            raw: list[tuple[str, int]] = []
            drv.tap = lambda name, stream, payload, t: raw.append((stream, len(payload)))
            frames = await collect(drv, 3)
        finally:
            st.cancel()
            sim.close()
        truth = sim.last[0]
        f = frames[-1]
        assert (f.width, f.height, f.encoding, f.image.shape) == (160, 120, "bgr8", (120, 160, 3))
        assert [x.frame_id for x in frames] == [1, 2, 3]
        target = f.image[truth.mask == 0].astype(float).mean(0)
        sea = f.image[(truth.mask == -1) & np.isfinite(truth.depth)].astype(float).mean(0)
        assert np.abs(target - sea).max() > 30  # a red hull on a blue sea
        sizes = [n for stream, n in raw if stream == "frames"]
        assert sizes
        assert min(sizes) > 500  # JPEG payloads, recorded raw
        assert {stream for stream, _ in raw} <= {"frames", "stamps"}
        assert drv.counters["corrupt_frames"] == 0
    asyncio.run(main())


def test_side_by_side_stream_is_split() -> None:
    async def main() -> None:
        sim = make_sim(side_by_side=True)
        st = asyncio.create_task(sim.run())
        try:
            frames = await collect(driver(sim.url, side_by_side=True), 2)
        finally:
            st.cancel()
            sim.close()
        assert [f.sensor for f in frames] == ["cam/left", "cam/right"]
        assert frames[0].image.shape == frames[1].image.shape == (120, 160, 3)
    asyncio.run(main())


def test_missing_device_is_a_clear_error() -> None:
    drv = CameraDriver(SensorSpec("cam", "camera", Mount(),
                                  CameraOptions(device="/dev/video-does-not-exist")))
    with pytest.raises(DeviceOpenError, match="does not exist"):
        asyncio.run(drv.run(lambda m: None))


def test_gstreamer_without_support_says_so() -> None:
    from drivers.camera import gstreamer_available

    if gstreamer_available():
        pytest.skip("this OpenCV has GStreamer")
    drv = CameraDriver(SensorSpec("cam", "camera", Mount(),
                                  CameraOptions(gstreamer="videotestsrc ! appsink")))
    with pytest.raises(DeviceOpenError, match="GStreamer"):
        asyncio.run(drv.run(lambda m: None))


def test_options_need_exactly_one_source() -> None:
    with pytest.raises(ValueError, match="exactly one"):
        CameraOptions(device="/dev/video0", url="http://127.0.0.1:1/")
    with pytest.raises(ValueError, match="url must be"):
        CameraOptions(url="ftp://x/")
    o = CameraOptions(file="x.mp4", mode="thermal16", kelvin_gain=0.01)
    assert o.to_kelvin(np.array([30000], np.uint16))[0] == pytest.approx(300.0)


def test_simulated_thermal16_stream_with_header_time_stamps() -> None:
    async def main() -> tuple[list[ImageFrame], CameraDriver]:
        sim = make_sim(mode="thermal16", trigger_aligned=True)
        st = asyncio.create_task(sim.run())
        try:
            drv = driver(sim.url, mode="thermal16", timestamps="header", stall_s=2.0)
            return await collect(drv, 3), drv
        finally:
            st.cancel()
            sim.close()

    frames, drv = asyncio.run(main())
    for f in frames:
        assert (f.encoding, f.image.dtype) == ("mono16", np.uint16)
        assert f.time_quality == TimeQuality.SENSOR
        assert f.t_ns % 50_000_000 == 0  # the render instants: 20 fps aligned to UTC
        assert f.radiometric == (0.01, 0.0)
        k = f.kelvin()
        assert 250.0 < float(np.median(k)) < 320.0  # sea and sky, in kelvin
    assert drv.counters["wrong_pixel_format"] == drv.counters["corrupt_frames"] == 0
