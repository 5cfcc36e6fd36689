"""Simulated side-by-side stereo camera -> MJPEG on loopback -> the real camera driver ->
stereo depth: the target's depth at 20 m within 5 % of the simulator's ground truth, and
the left-right check flags the band beside it that only one camera sees."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np

from drivers.camera import CameraDriver, CameraOptions
from edge.config import Mount, SensorSpec
from edge.messages import ImageFrame
from edge.perception.stereo import SgbmParams, StereoMatcher, stereo_confidence
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.runner import parse_scenario
from simulators.world import World
from tests.camera_stream import collect

FX, BASELINE, W, H = 800.0, 0.3, 640, 480


def make_sim(east: float = 0.0, **lens: float) -> CameraSim:
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
        {"id": "boat", "class": "motor_boat", "position": {"north": 20.0, "east": east},
         "course_deg": 90.0, "size": {"length": 7.0, "width": 2.6, "height": 2.6}}]})
    clock = SimClock(speed=1.0)
    spec = SimDeviceSpec("stereo", "camera", Mount(z=-2.0), None, CameraSimOptions(
        width=W, height=H, fx=FX, fy=FX, fps=5, side_by_side=True, baseline_m=BASELINE,
        jpeg_quality=95, **lens))
    return CameraSim(spec, World(scen, clock.start_ns), clock)


async def frames_from_driver(sim: CameraSim, n: int) -> list[ImageFrame]:
    return await frames_from(CameraDriver(SensorSpec("stereo", "camera", Mount(), CameraOptions(
        url=sim.url, side_by_side=True, stall_s=3.0))), n)


async def frames_from(drv: CameraDriver, n: int) -> list[ImageFrame]:
    """``n`` stereo pairs' worth of frames."""
    return await collect(drv, 2 * n, timeout=15)


def test_stereo_depth_of_the_target_from_the_real_stream():
    async def main() -> tuple[list[ImageFrame], object]:
        sim = make_sim()
        st = asyncio.create_task(sim.run())
        try:
            frames = await frames_from_driver(sim, 4)
        finally:
            st.cancel()
            sim.close()
        return frames, sim.last

    frames, truth = asyncio.run(main())
    t_left = truth[0]
    matcher = StereoMatcher(SgbmParams(num_disparities=64, block_size=5), focal_px=FX,
                            baseline_m=BASELINE)
    target = (t_left.mask == 0) & np.isfinite(t_left.depth)
    # the hull's interior (away from its outline, where block matching smears)
    inner = cv2.erode(target.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    expected = float(np.median(t_left.depth[inner]))
    pairs = [(f, next((g for g in frames if g.sensor.endswith("/right")
                       and g.frame_id == f.frame_id), None))
             for f in frames if f.sensor.endswith("/left")]
    results = [matcher.compute(f.image, r.image) for f, r in pairs if r is not None]
    assert len(results) >= 2
    # judged over every pair (the scene is static, only the sensor noise differs): one pair's
    # median over a plain hull wanders by up to ~0.6 px of its 12.8 px disparity
    measured_each = []
    for res in results:
        ok = inner & res.valid & np.isfinite(res.depth)
        assert ok.sum() > 0.3 * inner.sum()
        measured_each.append(float(np.median(res.depth[ok])))
    measured = float(np.median(measured_each))
    assert abs(measured - expected) / expected < 0.05, (measured_each, expected)
    # the occluded band: background just left of the hull is seen by the left camera only
    cols = np.flatnonzero(target.any(axis=0))
    rows = np.flatnonzero(target.any(axis=1))
    d_px = FX * BASELINE / expected
    band = (int(rows[0]), int(cols[0] - d_px), int(rows[-1]), int(cols[0]) - 1)
    inside = (int(rows[0]), int(cols[0] + 10), int(rows[-1]), int(cols[-1] - 10))
    # one pair's 1.5 DN of noise on a plain hull can leave its interior as inconsistent as the
    # 12 px band: the median over the pairs again
    assert all(res.inconsistent is not None for res in results)
    conf = [(stereo_confidence(res.inconsistent, band), stereo_confidence(res.inconsistent, inside))
            for res in results]
    band_c, inside_c = np.median(np.array(conf), axis=0)
    assert band_c < inside_c, conf


DIST = np.array([-0.32, 0.11, 0.0006, -0.0004, 0.0])  # a wide-angle lens


def write_calibration(path: str) -> None:
    """An OpenCV stereo calibration of the simulated pair (as stereoCalibrate would write it):
    both lenses distorted, the right camera BASELINE to starboard (optical +x)."""
    K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]])
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.write("image_height", H)
    for key, value in (("K1", K), ("D1", DIST), ("K2", K), ("D2", DIST), ("R", np.eye(3)),
                       ("T", np.array([-BASELINE, 0.0, 0.0]))):
        fs.write(key, value)
    fs.release()


def test_distorted_stereo_rectified_by_the_driver_from_a_calibration_file(tmp_path):
    """Wide-angle lenses: the driver rectifies with the calibration file, and the depth of the
    20 m target from its rectified pair, with the rectified focal length and baseline it
    reports, agrees with the simulator's truth."""
    cal = str(tmp_path / "stereo.yaml")
    write_calibration(cal)

    async def main() -> tuple[list[ImageFrame], object, CameraDriver]:
        sim = make_sim(k1=DIST[0], k2=DIST[1], p1=DIST[2], p2=DIST[3], k3=DIST[4])
        drv = CameraDriver(SensorSpec("stereo", "camera", Mount(), CameraOptions(
            url=sim.url, side_by_side=True, calibration=cal, stall_s=3.0)))
        st = asyncio.create_task(sim.run())
        try:
            frames = await frames_from(drv, 5)
        finally:
            st.cancel()
            sim.close()
        return frames, sim, drv

    frames, sim, drv = asyncio.run(main())
    rect = drv.notes["rectification"]
    # ground truth carried into the rectified image the way the driver carries pixels (the
    # rectifying rotation is the identity for this pair, so z-depth is unchanged)
    m1 = drv.rectifier.stereo._rectify()["map1"]  # type: ignore[union-attr]
    matcher = StereoMatcher(SgbmParams(num_disparities=64, block_size=5),
                            focal_px=rect["focal_px"], baseline_m=rect["baseline_m"])
    pairs = [(f, r) for f in frames if f.sensor.endswith("/left")
             for r in frames if r.sensor.endswith("/right") and r.frame_id == f.frame_id]
    assert len(pairs) >= 3

    def depth_error(res: object, mask: np.ndarray, depth: np.ndarray) -> float:
        inner = cv2.erode((mask == 0).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        ok = inner & res.valid & np.isfinite(res.depth)  # type: ignore[attr-defined]
        assert ok.sum() > 0.3 * inner.sum()
        return float(np.median(res.depth[ok] / depth[ok])) - 1.0  # type: ignore[attr-defined]

    errors = []
    for left, right in pairs:
        truth = sim.render(left.t_ns)  # type: ignore[attr-defined]
        mask = cv2.remap(truth[0].mask.astype(np.float32), m1[0], m1[1], cv2.INTER_NEAREST,
                         borderValue=-1)
        depth = cv2.remap(truth[0].depth, m1[0], m1[1], cv2.INTER_NEAREST)
        errors.append(depth_error(matcher.compute(left.image, right.image), mask, depth))
    # the median over the pairs: the sensor noise of one pair (1.5 DN in daylight) moves a
    # plain hull's depth by several %; within 5 % as the issue asks; in fact within 3 %: the
    # images not rectified but taken with the rectified focal length would be off by
    # 800 / 777 px and the lens' distortion
    rectified = float(np.median(errors))
    assert abs(rectified) < 0.03, errors
