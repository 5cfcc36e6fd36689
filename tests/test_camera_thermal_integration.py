"""Simulated thermal cameras -> their streams on loopback -> the real camera driver -> the
thermal hot-spot detector (paper 003): the radiometric stream (16-bit PNG parts) with
hardware-trigger time stamps, and the 8-bit AGC stream (grey JPEG).

Targets move, so a frame labelled with the wrong instant would not match the simulator's
render of that instant: the radiometric frames are compared count for count with it.
"""

from __future__ import annotations

import asyncio

import numpy as np

from drivers.camera import CameraDriver, CameraOptions, ImageFrame
from edge.config import Mount, SensorSpec
from edge.messages import TimeQuality
from plugins.detectors.thermal_hotspot import ThermalHotspotDetector, ThermalHotspotOptions
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.runner import parse_scenario
from simulators.world import World
from tests.camera_stream import collect

FPS = 10.0
SCENARIO = {"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
    {"id": "boat", "class": "motor_boat", "position": {"north": 30.0, "east": -6.0},
     "course_deg": 270.0, "speed_mps": 4.0},  # stern and engine towards the camera's right
    {"id": "buoy", "class": "buoy", "position": {"north": 25.0, "east": 7.0}},
    {"id": "ship", "class": "ship", "position": {"north": 120.0, "east": 20.0},
     "course_deg": 90.0, "speed_mps": 3.0}]}


def make_sim(mode: str) -> CameraSim:
    clock = SimClock(speed=1.0)
    spec = SimDeviceSpec("thermal", "camera", Mount(x=2.0, z=-3.0), None, CameraSimOptions(
        mode=mode, fps=FPS, trigger_aligned=True, latency_ms=30.0, jpeg_quality=95))
    return CameraSim(spec, World(parse_scenario(SCENARIO), clock.start_ns), clock)


async def stream(sim: CameraSim, n: int, **opts: object) -> tuple[list[ImageFrame], CameraDriver]:
    drv = CameraDriver(SensorSpec("thermal", "camera", Mount(x=2.0, z=-3.0),
                                  CameraOptions(url=sim.url, stall_s=3.0, **opts)))
    sim_task = asyncio.create_task(sim.run())
    try:
        got = await collect(drv, n, timeout=20)
    finally:
        sim_task.cancel()
        await asyncio.gather(sim_task, return_exceptions=True)
        sim.close()
    return got, drv


def boxes_on(mask: np.ndarray, boxes: list, label: int) -> list:
    """The boxes whose centre pixel belongs to target ``label`` in the ground-truth mask."""
    out = []
    for b in boxes:
        u, v = int((b.x0 + b.x1) / 2), int((b.y0 + b.y1) / 2)
        if mask[v, u] == label:
            out.append(b)
    return out


def test_radiometric_stream_with_trigger_times_and_its_hot_spots():
    sim = make_sim("thermal16")
    frames, drv = asyncio.run(stream(sim, 3, mode="thermal16", timestamps="trigger",
                                     trigger={"rate_hz": FPS, "latency_ms": 30.0,
                                              "max_error_ms": 60.0}))
    assert drv.counters["trigger_misses"] == 0
    detector = ThermalHotspotDetector(ThermalHotspotOptions(temperature_threshold_k=313.15))
    for f in frames:
        assert f.time_quality == TimeQuality.GNSS
        assert f.t_ns % round(1e9 / FPS) == 0
        truth = sim.render(f.t_ns)[0]  # the simulator's picture of the labelled instant
        assert np.array_equal(f.image, truth.image), "frame time is not its render instant"
        kelvin = f.kelvin()
        assert np.abs(kelvin - truth.kelvin).max() <= 0.006  # 0.01 K counts, rounded
        water = truth.mask < 0
        assert np.median(kelvin[water]) < np.median(kelvin[truth.mask == 0]) < kelvin.max()
        hot = detector.detect(kelvin)
        # the motor boat's engine and the ship's funnel are hot; the buoy and the sea are not
        assert len(boxes_on(truth.mask, hot, 0)) == 1
        assert len(boxes_on(truth.mask, hot, 2)) == 1
        assert not boxes_on(truth.mask, hot, 1)
        assert len(hot) == 2


def test_agc_8bit_stream_and_paper_003_threshold():
    sim = make_sim("thermal8")
    frames, drv = asyncio.run(stream(sim, 2, mode="thermal8", timestamps="header"))
    detector = ThermalHotspotDetector(ThermalHotspotOptions(threshold=128))
    for f in frames:
        assert (f.encoding, f.image.dtype, f.time_quality) == ("mono8", np.uint8,
                                                               TimeQuality.SENSOR)
        truth = sim.render(f.t_ns)[0]
        assert np.abs(f.image.astype(int) - truth.image).mean() < 2.0  # JPEG, otherwise same
        hot = detector.detect(f.image)
        assert len(boxes_on(truth.mask, hot, 0)) == 1
        assert not boxes_on(truth.mask, hot, 1)
    assert drv.counters["corrupt_frames"] == 0
