"""The real camera driver against a tiny multipart HTTP server on loopback: 16-bit PNG
thermal, wrong pixel formats, corrupt and non-image parts, X-Timestamp and trigger time
stamps, two streams paired into stereo, a calibration that does not fit, and the recording of
it all replayed through ``make_decoder``."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from drivers.camera import CameraDriver, CameraOptions, ImageFrame
from edge.config import Mount, SensorSpec, problems_from
from edge.errors import DeviceOpenError, DriverError
from edge.messages import TimeQuality
from tests.camera_stream import PartServer, jpeg, png

MS = 1_000_000
NS = 1_000_000_000


def make(url: str, **opts: object) -> CameraDriver:
    return CameraDriver(SensorSpec("cam", "camera", Mount(), CameraOptions(url=url, **opts)))


def recorded(drv: CameraDriver) -> list[tuple[str, bytes, int]]:
    raw: list[tuple[str, bytes, int]] = []
    drv.tap = lambda name, stream, payload, t: raw.append((stream, payload, t))
    return raw


def run_with(drv: CameraDriver, servers: list[PartServer], send: Callable[[], None],
             n: int, timeout: float = 10.0) -> list[ImageFrame]:
    """Run the driver, call ``send`` (in a thread) once every server has its client, and
    return the first ``n`` frames published."""

    async def main() -> list[ImageFrame]:
        got: list[ImageFrame] = []
        done = asyncio.Event()

        def publish(m: object) -> None:
            got.append(m)  # type: ignore[arg-type]
            if len(got) >= n:
                done.set()

        task = asyncio.create_task(drv.run(publish))

        def feeder() -> None:
            for s in servers:
                s.wait_client()
            send()

        th = threading.Thread(target=feeder, daemon=True)
        th.start()
        try:
            waiter = asyncio.ensure_future(done.wait())
            finished, _ = await asyncio.wait({task, waiter}, timeout=timeout,
                                             return_when=asyncio.FIRST_COMPLETED)
            if task in finished:
                waiter.cancel()
                task.result()  # raises the driver's error
            assert waiter in finished, f"only {len(got)} of {n} frames"
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        th.join(2)
        return got

    return asyncio.run(main())


def run_until_error(drv: CameraDriver, servers: list[PartServer], send: Callable[[], None],
                    timeout: float = 10.0) -> tuple[BaseException, list[ImageFrame]]:
    got: list[ImageFrame] = []

    async def main() -> BaseException:
        task = asyncio.create_task(drv.run(got.append))  # type: ignore[arg-type]

        def feeder() -> None:
            for s in servers:
                s.wait_client()
            send()

        threading.Thread(target=feeder, daemon=True).start()
        try:
            await asyncio.wait_for(task, timeout)
        except Exception as err:  # noqa: BLE001 - the error is what the test looks at
            return err
        raise AssertionError("the driver returned")

    return asyncio.run(main()), got


@pytest.fixture
def server():
    s = PartServer()
    yield s
    s.close()


@pytest.fixture
def server2():
    s = PartServer()
    yield s
    s.close()


def counts(seed: int = 0, shape: tuple[int, int] = (60, 80)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(27000, 32000, shape).astype(np.uint16)


def test_thermal16_png_parts_are_radiometric_and_replay_the_same(server: PartServer) -> None:
    drv = make(server.url, mode="thermal16", kelvin_gain=0.01, kelvin_offset=-10.0)
    raw = recorded(drv)
    imgs = [counts(i) for i in range(3)]

    def send() -> None:
        for im in imgs:
            server.send(png(im), "image/png")

    frames = run_with(drv, [server], send, 3)
    for f, im in zip(frames, imgs, strict=True):
        assert (f.encoding, f.image.dtype, f.image.shape) == ("mono16", np.uint16, (60, 80))
        np.testing.assert_array_equal(f.image, im)
        assert f.radiometric == (0.01, -10.0)
        np.testing.assert_allclose(f.kelvin(), im * 0.01 - 10.0, rtol=1e-6)
        assert f.time_quality == TimeQuality.HOST
    dec = drv.make_decoder()
    again = [m for stream, payload, t in raw for m in dec.feed(stream, payload, t)]
    assert [(m.t_ns, m.frame_id) for m in again] == [(f.t_ns, f.frame_id) for f in frames]  # type: ignore[union-attr]
    np.testing.assert_array_equal(again[2].image, imgs[2])  # type: ignore[union-attr]


def test_a_wrong_pixel_format_is_counted_warned_once_and_dropped(
        server: PartServer, caplog: pytest.LogCaptureFixture) -> None:
    drv = make(server.url, mode="thermal16")
    eight = jpeg(np.full((60, 80, 3), 128, np.uint8))

    def send() -> None:
        for _ in range(3):
            server.send(eight)
        server.send(png(np.full((60, 80), 128, np.uint8)), "image/png")  # 8-bit PNG: no better
        server.send(png(counts()), "image/png")

    with caplog.at_level(logging.WARNING, logger="drivers.camera"):
        (frame,) = run_with(drv, [server], send, 1)
    assert frame.encoding == "mono16"
    assert drv.counters["wrong_pixel_format"] == 4
    warnings = [r.getMessage() for r in caplog.records if "do not fit" in r.getMessage()]
    assert len(warnings) == 1
    assert "thermal16" in warnings[0]
    assert "8-bit 3-channel" in warnings[0]
    # and the other way round: a 16-bit PNG on a visual camera
    vis = CameraOptions(url=server.url)
    from drivers.camera import CameraDecoder

    dec = CameraDecoder("v", vis)
    assert dec.feed("frames", png(counts()), 1) == []
    assert dec.counters["wrong_pixel_format"] == 1
    assert len(dec.feed("frames", png(np.zeros((4, 6, 3), np.uint8)), 2)) == 1


def test_corrupt_and_non_image_parts_are_counted_and_a_stall_raises(server: PartServer) -> None:
    drv = make(server.url, stall_s=0.5)

    def send() -> None:
        server.send(b"\xff\xd8 not a jpeg at all")
        server.send(b"")
        server.send(b"\x89PNG\r\n\x1a\n truncated", "image/png")
        server.send(b'{"exposure": 3}', "application/json")

    err, got = run_until_error(drv, [server], send)
    assert isinstance(err, DriverError)
    assert "no frame" in str(err) or "no data" in str(err)
    assert got == []
    assert drv.counters["corrupt_frames"] == 3
    assert drv.counters["skipped_parts"] == 1


def test_a_closed_stream_is_a_driver_error(server: PartServer) -> None:
    drv = make(server.url)

    def send() -> None:
        server.send(jpeg(np.zeros((8, 8, 3), np.uint8)))
        server.end_streams()

    err, got = run_until_error(drv, [server], send)
    assert isinstance(err, DriverError)
    assert "closed" in str(err)
    assert len(got) == 1


def test_header_time_stamps_and_their_replay(server: PartServer) -> None:
    drv = make(server.url, timestamps="header")
    raw = recorded(drv)
    t0 = time.time_ns() - 500 * MS
    img = jpeg(np.full((30, 40, 3), 90, np.uint8))

    def send() -> None:
        server.send(img, headers={"X-Timestamp": str(t0)})
        server.send(img, headers={"X-Timestamp": str(t0 + 40 * MS)})
        server.send(img)  # no header: host time
        server.send(img, headers={"X-Timestamp": "garbage"})

    frames = run_with(drv, [server], send, 4)
    assert [f.t_ns for f in frames[:2]] == [t0, t0 + 40 * MS]
    assert [f.time_quality for f in frames] == [TimeQuality.SENSOR] * 2 + [TimeQuality.HOST] * 2
    assert frames[2].t_ns > t0 + 400 * MS
    assert drv.counters["header_missing"] == 2
    assert drv.counters["bad_header_stamps"] == 1
    assert [s for s, _, _ in raw] == ["stamps", "frames", "stamps", "frames", "frames",
                                      "stamps", "frames"]
    dec = drv.make_decoder()
    again = [m for stream, payload, t in raw for m in dec.feed(stream, payload, t)]
    assert [(m.t_ns, m.time_quality) for m in again] == \
        [(f.t_ns, f.time_quality) for f in frames]  # type: ignore[union-attr]


def test_trigger_time_stamps_snap_and_replay_the_same(server: PartServer) -> None:
    drv = make(server.url, timestamps="trigger",
               trigger={"rate_hz": 100, "latency_ms": 0, "max_error_ms": 9.999})
    raw = recorded(drv)
    img = jpeg(np.full((30, 40, 3), 90, np.uint8))

    def send() -> None:
        for _ in range(3):
            server.send(img)
            time.sleep(0.015)

    frames = run_with(drv, [server], send, 3)
    rx = [t for s, _, t in raw if s == "frames"]
    pulse = [t - t % (10 * MS) for t in rx]
    repeats = 0
    for f, t, p, before in zip(frames, rx, pulse, [None, *pulse], strict=False):
        if p == before:  # read in one 10 ms slot (a loaded host): one frame per pulse
            repeats += 1
            assert (f.t_ns, f.time_quality) == (t, TimeQuality.HOST)
        else:
            assert (f.t_ns, f.time_quality) == (p, TimeQuality.GNSS)
    assert drv.counters["trigger_repeats"] == repeats
    dec = drv.make_decoder()
    assert [m.t_ns for s, p, t in raw for m in dec.feed(s, p, t)] == \
        [f.t_ns for f in frames]  # type: ignore[union-attr]


def stereo_send(left: PartServer, right: PartServer, t0: int, n: int, *, drop: int = -1,
                offset: int = 0) -> Callable[[], None]:
    def send() -> None:
        for k in range(n):
            time.sleep(0.01)  # paced like a camera: the driver drops batches it lags behind
            t = t0 + k * 33 * MS
            left.send(jpeg(np.full((24, 32, 3), 10 * k, np.uint8)),
                      headers={"X-Timestamp": str(t)})
            if k != drop:
                right.send(jpeg(np.full((24, 32, 3), 10 * k + 5, np.uint8)),
                           headers={"X-Timestamp": str(t + offset + (k % 3 - 1) * MS)})
    return send


def test_two_streams_are_paired_by_time_stamp(server: PartServer, server2: PartServer) -> None:
    t0 = time.time_ns() - NS
    drv = make(server.url, right={"url": server2.url}, timestamps="header", max_skew_ms=5)
    raw = recorded(drv)
    frames = run_with(drv, [server, server2], stereo_send(server, server2, t0, 12, drop=5), 22)
    lefts = [f for f in frames if f.sensor == "cam/left"]
    rights = [f for f in frames if f.sensor == "cam/right"]
    assert len(lefts) == len(rights) == 11
    for a, b in zip(lefts, rights, strict=True):
        assert a.frame_id == b.frame_id
        assert abs(a.t_ns - b.t_ns) <= MS
        assert int(b.image.mean()) - int(a.image.mean()) in range(3, 8)  # the same k
    assert sorted(f.frame_id for f in lefts) == list(range(1, 12))
    assert 5 not in {(f.t_ns - t0) // (33 * MS) for f in lefts}
    assert drv.counters["unpaired_left"] == 1
    assert drv.counters["unpaired_right"] == 0
    assert {s for s, _, _ in raw} == {"frames", "stamps", "right", "right_stamps"}
    # the recording replays into the same pairs, even with the two sides' packets in an
    # order the live threads did not have (all left first)
    ordered = [r for r in raw if not r[0].startswith("right")] + \
        [r for r in raw if r[0].startswith("right")]
    dec = drv.make_decoder()
    again = [m for s, p, t in ordered for m in dec.feed(s, p, t)]
    assert sorted((m.sensor, m.t_ns) for m in again) == \
        sorted((f.sensor, f.t_ns) for f in frames)  # type: ignore[union-attr]


def test_a_clock_offset_between_the_streams_is_named_in_the_stall(
        server: PartServer, server2: PartServer) -> None:
    t0 = time.time_ns() - NS
    drv = make(server.url, right={"url": server2.url}, timestamps="header", max_skew_ms=5,
               stall_s=0.8)
    err, got = run_until_error(drv, [server, server2],
                               stereo_send(server, server2, t0, 12, offset=12 * MS))
    assert isinstance(err, DriverError)
    assert got == []
    assert "no stereo pair" in str(err)
    assert "unpaired" in str(err)
    assert "right_offset_ms: 12" in str(err)


def test_right_offset_ms_repairs_it(server: PartServer, server2: PartServer) -> None:
    t0 = time.time_ns() - NS
    drv = make(server.url, right={"url": server2.url}, timestamps="header", max_skew_ms=5,
               right_offset_ms=12)
    frames = run_with(drv, [server, server2],
                      stereo_send(server, server2, t0, 6, offset=12 * MS), 12)
    lefts = [f for f in frames if f.sensor == "cam/left"]
    rights = [f for f in frames if f.sensor == "cam/right"]
    assert len(rights) == len(lefts) == 6
    # the right frames carry their corrected times: within the 1 ms jitter of the left's
    assert [abs(b.t_ns - a.t_ns) <= MS for a, b in zip(lefts, rights, strict=True)] == [True] * 6
    assert drv.counters["unpaired_left"] == drv.counters["unpaired_right"] == 0


def test_a_stream_that_does_not_fit_the_calibration_raises(server: PartServer,
                                                           tmp_path: Path) -> None:
    from tests.test_camera_rectify import stereo_yaml

    drv = make(server.url, side_by_side=True, calibration=str(stereo_yaml(tmp_path)))
    assert drv.notes["rectification"]["rectified"]
    err, got = run_until_error(drv, [server],
                               lambda: server.send(jpeg(np.zeros((480, 1280, 3), np.uint8))))
    assert isinstance(err, DriverError)
    assert "320x240" in str(err)
    assert "640x480" in str(err)
    assert drv.counters["calibration_size_mismatch"] == 1
    assert drv.status()["problem"] == str(err)


def test_a_missing_right_device_is_a_clear_error(server: PartServer) -> None:
    drv = make(server.url, right={"device": "/dev/video-not-here"})
    with pytest.raises(DeviceOpenError, match="does not exist"):
        asyncio.run(drv.run(lambda m: None))
    drv.make_decoder()  # a device is recorded too (encoded frames): replay can decode it


def test_option_errors_name_the_key() -> None:
    def paths(**opts: object) -> dict[str, str]:
        with pytest.raises(ValidationError) as info:
            CameraOptions.model_validate(opts)
        return {p.path: p.expected for p in problems_from(info.value, ("sensors", "cam"))}

    p = paths(url="http://127.0.0.1:1/", right={"url": "ftp://x/"})
    assert "url must be" in p["sensors.cam.right.url"]
    p = paths(url="http://127.0.0.1:1/", right={"url": "http://a/", "device": "/dev/video1"})
    assert "exactly one" in p["sensors.cam.right"]
    p = paths(url="http://127.0.0.1:1/", right={"url": "http://a/", "colour": 1})
    assert "sensors.cam.right.colour" in p
    p = paths(url="http://127.0.0.1:1/", trigger={"rate_hz": 0}, timestamps="trigger")
    assert "sensors.cam.trigger.rate_hz" in p
    p = paths(url="http://127.0.0.1:1/", side_by_side=True, right={"url": "http://a/"})
    assert "exclude each other" in p["sensors.cam"]
    p = paths(url="http://127.0.0.1:1/", max_skew_ms=3)
    assert "'max_skew_ms' applies to a two-stream pair" in p["sensors.cam"]
    o = CameraOptions(url="http://a/", fps=20, width=64, height=48,
                      right={"url": "http://b/"})
    assert o.skew_ns == 25 * MS
    assert o.right_source().size == (64, 48)  # type: ignore[union-attr]
    assert CameraOptions(url="http://a/", right={"url": "http://b/"}, timestamps="trigger",
                         trigger={"rate_hz": 30}).skew_ns == 5 * MS
    assert cv2 is not None


@pytest.mark.parametrize("opts", [
    {"url": "http://a/", "fps": 5, "timestamps": "trigger", "trigger": {"rate_hz": 5}},
    {"url": "http://a/", "right": {"url": "http://b/"}, "max_skew_ms": 4},
    {"device": "/dev/video0", "side_by_side": True, "mode": "visual"},
    {"file": "x.mp4", "mode": "thermal16", "kelvin_gain": 0.04, "kelvin_offset": 273.15},
])
def test_options_round_trip_through_their_dump(opts: dict) -> None:
    """A recording stores the configuration with every default written out; it must load."""
    o = CameraOptions(**opts)
    assert CameraOptions(**o.model_dump()) == o
