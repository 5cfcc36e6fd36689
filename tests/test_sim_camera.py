"""The simulated camera: renders against the pinhole and plumb-bob models and the scenario's
geometry, darkness and lights, glare, and the stream's timing and X-Timestamp headers."""

from __future__ import annotations

import asyncio
import http.client
import itertools
import math
import urllib.parse
from collections.abc import Callable

import cv2
import numpy as np
import pytest

from edge.config import Mount
from simulators.camera import NS, CameraSim, CameraSimOptions, camera_pose, frame_times, project
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.runner import parse_scenario
from simulators.world import World

START = 1_700_000_000 * 1_000_000_000


def make_sim(yaw: float = 0.0, **opts: object) -> CameraSim:
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
        {"id": "q", "class": "quay", "position": {"north": 30.0, "east": 0.0},
         "size": {"length": 6.0, "width": 4.0, "height": 3.0}}]})
    clock = SimClock(START, speed=0)
    spec = SimDeviceSpec("cam", "camera", Mount(z=-2.5, yaw=yaw), None,
                         CameraSimOptions(width=320, height=240, fx=300, fy=300, **opts))
    return CameraSim(spec, World(scen, START), clock)


def test_projected_centre_and_depth_follow_the_pinhole_model() -> None:
    yaw = 10.0
    view = make_sim(yaw).render(START)[0]
    ys, xs = np.nonzero(view.mask == 0)
    assert len(xs) > 100
    # near face: north 27, east -2..2, from d = -3 (top) to the waterline; camera at d = -2.5
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    fwd = 27.0 * c  # face centre (27, 0, -1.5) seen from (0, 0, -2.5), yawed 10 deg
    u = 160.0 + 300.0 * (-27.0 * s) / fwd
    v = 120.0 + 300.0 * 1.0 / fwd
    assert (xs.min() + xs.max()) / 2 == pytest.approx(u, abs=2.0)
    assert (ys.min() + ys.max()) / 2 == pytest.approx(v, abs=2.0)
    assert view.depth[round(v), round(u)] == pytest.approx(fwd, abs=0.1)


def test_depth_truth_at_the_target_is_its_range() -> None:
    view = make_sim().render(START)[0]
    assert view.mask[130, 160] == 0
    assert view.depth[130, 160] == pytest.approx(27.0, abs=1e-3)
    assert view.mask[5, 160] == -1
    assert np.isinf(view.depth[5, 160])
    sea_d = view.depth[230, 160]  # sea below: the ray reaches d = 0 at 2.5 * 300 / 110 m
    assert view.mask[230, 160] == -1
    assert sea_d == pytest.approx(2.5 * 300 / 110, rel=1e-3)


def test_fog_reduces_contrast() -> None:
    def contrast(view) -> float:  # type: ignore[no-untyped-def]
        img = view.image.astype(np.float64)
        sea = (view.mask == -1) & (view.depth > 20) & (view.depth < 27)  # sea beside it
        return float(np.linalg.norm(img[view.mask == 0].mean(0) - img[sea].mean(0)))

    clear = make_sim().render(START)[0]
    foggy = make_sim(fog_visibility_m=60.0).render(START)[0]
    assert np.array_equal(clear.mask, foggy.mask)
    assert contrast(foggy) < 0.6 * contrast(clear)
    assert foggy.image.std() < clear.image.std()


def test_side_by_side_renders_two_views_a_baseline_apart() -> None:
    left, right = make_sim(side_by_side=True, baseline_m=0.5).render(START)
    xl = np.nonzero(left.mask == 0)[1].mean()
    xr = np.nonzero(right.mask == 0)[1].mean()
    assert xl - xr == pytest.approx(300 * 0.5 / 27.0, abs=1.0)  # disparity f B / Z


# --- helpers for the stream tests ---------------------------------------------------------------

def read_parts(url: str, n: int, now: Callable[[], int], timeout: float = 10.0
               ) -> list[tuple[dict[str, str], bytes, int]]:
    """``n`` parts of a multipart/x-mixed-replace stream: (headers, body, sim time received)."""
    u = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname or "127.0.0.1", u.port, timeout=timeout)
    try:
        conn.request("GET", u.path)
        resp = conn.getresponse()
        ctype = resp.getheader("Content-Type", "")
        assert resp.status == 200
        assert ctype.startswith("multipart/x-mixed-replace"), ctype
        boundary = b"--" + ctype.split("boundary=")[1].encode()
        parts = []
        while len(parts) < n:
            if resp.readline().strip() != boundary:
                continue
            headers = {}
            while (line := resp.readline().strip()):
                key, _, value = line.decode("latin-1").partition(":")
                headers[key.strip().lower()] = value.strip()
            body = resp.read(int(headers["content-length"]))
            parts.append((headers, body, now()))
        return parts
    finally:
        conn.close()


def stream_parts(sim: CameraSim, n: int) -> list[tuple[dict[str, str], bytes, int]]:
    async def main() -> list[tuple[dict[str, str], bytes, int]]:
        task = asyncio.create_task(sim.run())
        try:
            return await asyncio.to_thread(read_parts, sim.url, n, sim.clock.now_ns)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            sim.close()
    return asyncio.run(main())


def scene_sim(targets: list[dict[str, object]], mount: Mount | None = None,
              clock: SimClock | None = None, **opts: object) -> CameraSim:
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": targets})
    clock = clock or SimClock(START, speed=0)
    spec = SimDeviceSpec("cam", "camera", mount or Mount(z=-2.5), None,
                         CameraSimOptions(**{"width": 320, "height": 240, "fx": 300.0,
                                             "fy": 300.0, **opts}))
    return CameraSim(spec, World(scen, clock.start_ns), clock)


def blob_x(img: np.ndarray, colour: str) -> float | None:
    """Mean column of strongly red / green / white pixels, or None if there are none."""
    b, g, r = (img[..., i].astype(int) for i in range(3))
    sel = {"red": (r > 150) & (r > 2 * g) & (r > 2 * b),
           "green": (g > 150) & (g > 2 * r),
           "white": (r > 200) & (g > 200) & (b > 200)}[colour]
    return float(np.nonzero(sel)[1].mean()) if sel.any() else None


# --- darkness -----------------------------------------------------------------------------------

HEAD_ON = [{"id": "mb", "class": "motor_boat", "position": {"north": 30.0, "east": 0.0},
            "course_deg": 180.0}]


def test_night_is_dark_and_noisy_with_the_sidelights_on_the_correct_sides() -> None:
    day = scene_sim(HEAD_ON).render(START)[0]
    night = scene_sim(HEAD_ON, light="night").render(START)[0]
    assert np.array_equal(day.mask, night.mask)
    assert night.image.mean() < 0.25 * day.image.mean()
    sky = (slice(5, 40), slice(20, 300))  # sensor noise on the smooth sky
    assert night.image[sky].astype(float).std(axis=1).mean() > 2.0
    # daylight keeps the CMOS noise floor (camera_effects.NOISE_FLOOR_DN, 1.5 DN) and no more
    assert 1.0 < day.image[sky].astype(float).std(axis=1).mean() < 2.2
    # coming head-on: its port (red) light is on our right, starboard (green) on our left
    red, green = blob_x(night.image, "red"), blob_x(night.image, "green")
    assert red is not None
    assert green is not None
    assert red > green + 3
    hull = np.nonzero(day.mask == 0)
    assert hull[1].min() - 3 <= green < red <= hull[1].max() + 3
    ys, xs = np.nonzero(night.image.min(axis=2) > 200)  # the white masthead light, above
    assert len(ys)
    assert ys.mean() < hull[0].min()
    assert green < xs.mean() < red
    assert blob_x(day.image, "red") is None  # daylight: no lights drawn


def test_a_crossing_vessel_shows_only_the_sidelight_of_the_side_we_see() -> None:
    crossing = [{**HEAD_ON[0], "course_deg": 90.0}]  # heading east: we see its starboard side
    img = scene_sim(crossing, light="night").render(START)[0].image
    assert blob_x(img, "green") is not None
    assert blob_x(img, "red") is None
    away = [{**HEAD_ON[0], "course_deg": 0.0}]  # heading away: the white sternlight only
    img = scene_sim(away, light="night").render(START)[0].image
    assert blob_x(img, "green") is None
    assert blob_x(img, "red") is None
    assert blob_x(img, "white") is not None


# --- glare --------------------------------------------------------------------------------------

QUAY_AHEAD = [{"id": "q", "class": "quay", "position": {"north": 60.0, "east": 0.0},
               "course_deg": 90.0, "size": {"length": 20.0, "width": 4.0, "height": 3.0}}]


def test_glare_brightens_around_the_sun_and_lowers_contrast() -> None:
    sun = {"sun_azimuth_deg": 0.0, "sun_elevation_deg": 6.0}
    plain = scene_sim(QUAY_AHEAD, glare=False, **sun).render(START)[0]
    glary = scene_sim(QUAY_AHEAD, glare=True, **sun).render(START)[0]
    v_sun = round(120 - 300 * math.tan(math.radians(6.0)))
    win = (slice(v_sun - 10, v_sun + 11), slice(150, 171))
    assert glary.image[win].mean() > plain.image[win].mean() + 30
    assert glary.image[v_sun, 160].min() == 255  # the sun's disc

    def contrast(view: object) -> float:
        img = view.image.astype(float)  # type: ignore[attr-defined]
        sea = (view.mask == -1) & np.isfinite(view.depth) & (view.depth > 30)  # type: ignore
        return float(np.linalg.norm(img[view.mask == 0].mean(0) - img[sea].mean(0)))  # type: ignore
    assert contrast(glary) < 0.8 * contrast(plain)
    glint = (slice(v_sun + 40, 240), slice(140, 181))  # the sun's path on the sea below it
    assert glary.image[glint].mean() > plain.image[glint].mean() + 10
    # the sun behind us: no glare at all
    behind = {"sun_azimuth_deg": 180.0, "sun_elevation_deg": 6.0}
    a = scene_sim(QUAY_AHEAD, glare=True, **behind).render(START)[0]
    b = scene_sim(QUAY_AHEAD, glare=False, **behind).render(START)[0]
    assert np.array_equal(a.image, b.image)


# --- lens distortion ----------------------------------------------------------------------------

def test_distorted_render_matches_cv2_project_points() -> None:
    dist = {"k1": -0.35, "k2": 0.08, "p1": 0.002, "p2": -0.001, "k3": 0.0}
    box = [{"id": "q", "class": "quay", "position": {"north": 18.0, "east": 6.0},
            "size": {"length": 6.0, "width": 4.0, "height": 3.0}}]  # south face at north 15
    sim = scene_sim(box, fx=250.0, fy=250.0, **dist)
    view = sim.render(START)[0]
    k = sim.intrinsics
    centre, rot = camera_pose(sim.world, START, sim._mount_r, sim._mount_t)
    r_opt = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]) @ rot.T  # NED->optical
    rvec, _ = cv2.Rodrigues(r_opt)
    tvec = -r_opt @ centre
    coeffs = np.array([dist[c] for c in ("k1", "k2", "p1", "p2", "k3")])

    def pixels(pts: list[tuple[float, float, float]], d: np.ndarray | None) -> np.ndarray:
        uv, _ = cv2.projectPoints(np.array(pts, np.float64), rvec, tvec, k.matrix, d)
        return np.rint(uv.reshape(-1, 2)).astype(int)

    inside = [(15.0, e, d) for e in (4.4, 6.0, 7.6) for d in (-2.6, -1.5, -0.4)]
    outside = [(15.0, 8.4, -1.5), (15.0, 6.0, -3.4)]  # beside the face, above its top
    for u, v in pixels(inside, coeffs):
        assert 0 <= u < 320
        assert 0 <= v < 240
        assert view.mask[v, u] == 0, (u, v)
        assert view.depth[v, u] == pytest.approx(15.0, abs=0.05)
    for u, v in pixels(outside, coeffs):
        assert view.mask[v, u] == -1, (u, v)
    # without the distortion the near-edge point would miss: the test can tell the difference
    (u, v), = pixels([(15.0, 7.6, -1.5)], None)
    assert view.mask[v, u] == -1
    # and project() agrees with OpenCV
    uv, z = project(np.array(inside), centre, rot, k)
    assert np.allclose(uv, cv2.projectPoints(np.array(inside), rvec, tvec, k.matrix,
                                             coeffs)[0].reshape(-1, 2), atol=1e-6)


# --- timing and the wire ------------------------------------------------------------------------

def test_frame_times_are_whole_multiples_of_the_period_when_triggered() -> None:
    t0 = START + 123_456_789
    free = list(itertools.islice(frame_times(t0, 10.0, False), 3))
    assert free == [t0, t0 + 100_000_000, t0 + 200_000_000]
    aligned = list(itertools.islice(frame_times(t0, 10.0, True), 3))
    assert aligned == [START + 200_000_000, START + 300_000_000, START + 400_000_000]
    thirty = list(itertools.islice(frame_times(START + 1, 30.0, True), 31))
    assert thirty[0] == START + 33_333_333
    assert thirty[29] == START + NS
    assert all(abs(t * 30 - round(t * 30 / NS) * NS) < 30 for t in thirty)


def test_trigger_aligned_stream_carries_render_instants_in_x_timestamp() -> None:
    clock = SimClock(START + 123_456_789, speed=1.0)
    sim = scene_sim(QUAY_AHEAD, clock=clock, fps=20.0, trigger_aligned=True, latency_ms=40.0,
                    width=160, height=120, fx=150.0, fy=150.0)
    parts = stream_parts(sim, 3)
    stamps = [int(h["x-timestamp"]) for h, _, _ in parts]
    assert all(t % 50_000_000 == 0 for t in stamps)
    assert np.all(np.diff(stamps) == 50_000_000)
    for (headers, body, received), t in zip(parts, stamps, strict=True):
        assert headers["content-type"] == "image/jpeg"
        assert received >= t + 40_000_000  # published latency_ms after its instant
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (120, 160, 3)
    assert sim.last_t_ns is not None
    assert sim.last_t_ns >= stamps[-1]


def test_free_running_stream_stamps_every_part_too() -> None:
    clock = SimClock(START + 123_456_789, speed=1.0)
    sim = scene_sim(QUAY_AHEAD, clock=clock, fps=20.0, width=160, height=120, fx=150.0,
                    fy=150.0)
    stamps = [int(h["x-timestamp"]) for h, _, _ in stream_parts(sim, 2)]
    assert (stamps[0] - clock.start_ns) % 50_000_000 == 0
    assert stamps[1] - stamps[0] == 50_000_000


def test_no_bloom_when_the_sun_stands_behind_a_target() -> None:
    tall = [{**QUAY_AHEAD[0], "size": {"length": 20.0, "width": 4.0, "height": 12.0}}]
    sun = {"sun_azimuth_deg": 0.0, "sun_elevation_deg": 6.0}  # behind the 12 m wall at 60 m
    a = scene_sim(tall, glare=True, **sun).render(START)[0]
    b = scene_sim(tall, glare=False, **sun).render(START)[0]
    assert a.mask[round(120 - 300 * math.tan(math.radians(6.0))), 160] == 0
    assert np.array_equal(a.image, b.image)


@pytest.mark.parametrize("east", [2.0, 3.0, 3.0001, 2.9999])
def test_faces_seen_edge_on_never_give_negative_depth(east: float) -> None:
    """A hull side whose plane passes (almost) through the camera: its rasterised outline
    holds rays that meet the plane behind the camera; those pixels stay sea or sky."""
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
        {"id": "s", "class": "ship", "position": {"north": 40.0, "east": east},
         "size": {"length": 30.0, "width": 6.0, "height": 8.0}}]})
    clock = SimClock(speed=0)
    spec = SimDeviceSpec("cam", "camera", Mount(), None,
                         CameraSimOptions(width=320, height=240, fx=250, fy=250, fog_visibility_m=500))
    view = CameraSim(spec, World(scen, clock.start_ns), clock).render(clock.start_ns)[0]
    assert np.all(view.depth > 0)
    assert np.all(np.isfinite(view.image))
    on = view.mask == 0
    assert on.any()
    assert np.isfinite(view.depth[on]).all()
