"""The integration test's bow camera (simulated, trigger-aligned MJPEG, 640x480 at 5 Hz)
through the real driver with ``timestamps: trigger`` while two busy loops load the machine:
frames keep their trigger instants. Count-based; no timing is asserted."""

from __future__ import annotations

import asyncio
import subprocess
import sys

from drivers.camera import CameraDriver, CameraOptions
from edge.config import Mount, SensorSpec
from edge.messages import TimeQuality
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.runner import parse_scenario
from simulators.world import World
from tests.camera_stream import collect

N = 15


async def stream() -> tuple[list, list[int], CameraDriver]:
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
        {"id": "q", "class": "ship", "position": {"north": 60.0, "east": 0.0}}]})
    clock = SimClock(speed=1.0)
    sim = CameraSim(SimDeviceSpec("cam", "camera", Mount(z=-3.0), None, CameraSimOptions(
        width=640, height=480, fx=500, fy=500, fps=5, trigger_aligned=True, latency_ms=30)),
        World(scen, clock.start_ns), clock)
    drv = CameraDriver(SensorSpec("cam", "camera", Mount(), CameraOptions(
        url=sim.url, fps=5, timestamps="trigger", stall_s=5.0,
        trigger={"rate_hz": 5, "latency_ms": 30, "max_error_ms": 80})))
    stamps: list[int] = []
    drv.tap = lambda name, s, payload, t: stamps.append(int(payload)) if s == "stamps" else None
    task = asyncio.create_task(sim.run())
    try:
        frames = await collect(drv, N, timeout=60)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sim.close()
    return frames, stamps, drv


def test_trigger_labels_hold_with_two_busy_loops_beside() -> None:
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        frames, stamps, drv = asyncio.run(stream())
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert len(frames) == N
    assert drv.counters["trigger_misses"] <= 0.1 * drv.counters["frames"], drv.counters
    # the simulator's X-Timestamp is the render instant: a labelled frame carries exactly it
    labelled = [(f.t_ns, s) for f, s in zip(frames, stamps, strict=False)
                if f.time_quality == TimeQuality.GNSS]
    assert len(labelled) >= 0.9 * N
    assert all(t == s for t, s in labelled)
