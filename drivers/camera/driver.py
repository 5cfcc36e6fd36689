"""Cameras on OpenCV capture (driver "camera"): a V4L2 device, a GStreamer pipeline, a
network stream or a file; visual, 8-bit thermal or 16-bit radiometric thermal.

``cv2.VideoCapture.read`` blocks, so a worker thread grabs frames and hands them to the
event loop with ``call_soon_threadsafe``; ``run`` publishes them. An http(s) URL is read as
an MJPEG multipart stream by the driver itself (http.client), so the JPEG bytes are kept
for recordings (``raw("frames", jpeg, t)``) and replay decodes them with ``make_decoder``;
any other source goes through VideoCapture and records nothing raw. Capture time is host
UTC at the grab (TimeQuality.HOST): hardware-trigger timestamps need the timebase's trigger
clock, which does not exist yet. No frame for ``stall_s``, a disconnect or the end of a
file raises DriverError, and the supervisor reopens the camera with backoff.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import os
import threading
import time
from typing import Any, Literal
from urllib.parse import urlsplit

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from drivers.camera.frames import JpegDecoder, MjpegReader, boundary_of
from edge.config import SensorSpec
from edge.driver import Driver, Publish
from edge.errors import DeviceOpenError, DriverError
from edge.messages import Encoding, ImageFrame, TimeQuality

Mode = Literal["visual", "thermal8", "thermal16"]
ENCODING: dict[str, Encoding] = {"visual": "bgr8", "thermal8": "mono8", "thermal16": "mono16"}
QUEUE = 4  # frames waiting for the loop; older ones are dropped when it lags


class CameraOptions(BaseModel):
    """Exactly one source: ``device``, ``gstreamer``, ``url`` or ``file``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    device: str | None = Field(None, description="V4L2 device, e.g. /dev/video0")
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    fps: float | None = Field(None, gt=0)
    fourcc: str | None = Field(None, description="pixel format, e.g. MJPG, YUYV, Y16 ")
    gstreamer: str | None = Field(None, description="pipeline ending in appsink")
    url: str | None = Field(None, description="rtsp://, http:// (MJPEG) ...")
    file: str | None = None
    side_by_side: bool = Field(False, description="one stream holding left|right halves")
    mode: Mode = "visual"
    kelvin_gain: float = Field(0.01, gt=0, description="thermal16: K per raw count")
    kelvin_offset: float = Field(0.0, description="thermal16: K at raw 0")
    stall_s: float = Field(3.0, gt=0, description="no frame this long = a stalled camera")

    @field_validator("fourcc")
    @classmethod
    def _fourcc(cls, v: str | None) -> str | None:
        if v is not None and (len(v) != 4 or not v.isascii()):
            raise ValueError(f"fourcc is four ASCII characters, got {v!r}")
        return v

    @field_validator("url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        if v is not None and urlsplit(v).scheme not in ("rtsp", "rtsps", "http", "https"):
            raise ValueError(f"url must be rtsp://, rtsps://, http:// or https://, got {v!r}")
        return v

    @model_validator(mode="after")
    def _one_source(self) -> CameraOptions:
        n = sum(x is not None for x in (self.device, self.gstreamer, self.url, self.file))
        if n != 1:
            raise ValueError("set exactly one of 'device', 'gstreamer', 'url' or 'file'; "
                             f"got {n}")
        return self

    @property
    def mjpeg_http(self) -> bool:
        return self.url is not None and urlsplit(self.url).scheme in ("http", "https")

    def to_kelvin(self, raw: np.ndarray) -> np.ndarray:
        """Radiometric raw counts -> kelvin (float32), the linear TLinear-style mapping."""
        return (raw.astype(np.float32) * np.float32(self.kelvin_gain)
                + np.float32(self.kelvin_offset))


def gstreamer_available() -> bool:
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GStreamer:"):
            return "YES" in line
    return False


def open_capture(o: CameraOptions) -> cv2.VideoCapture:
    """A VideoCapture for a non-MJPEG source, configured; DeviceOpenError when it fails."""
    if o.gstreamer is not None:
        if not gstreamer_available():
            raise DeviceOpenError("this OpenCV build has no GStreamer support "
                                  "(cv2.getBuildInformation() says 'GStreamer: NO'); "
                                  "install an OpenCV built with GStreamer to read pipelines")
        cap = cv2.VideoCapture(o.gstreamer, cv2.CAP_GSTREAMER)
        what = f"GStreamer pipeline {o.gstreamer!r}"
    elif o.device is not None:
        if not os.path.exists(o.device):
            raise DeviceOpenError(f"camera device {o.device} does not exist (unplugged?)")
        cap = cv2.VideoCapture(o.device, cv2.CAP_V4L2)
        what = f"camera device {o.device}"
    elif o.file is not None:
        if not os.path.isfile(o.file):
            raise DeviceOpenError(f"video file {o.file} does not exist")
        cap = cv2.VideoCapture(o.file)
        what = f"video file {o.file}"
    else:
        assert o.url is not None  # the options insist on exactly one source
        cap = cv2.VideoCapture(o.url, cv2.CAP_FFMPEG)
        what = f"stream {o.url}"
    if not cap.isOpened():
        cap.release()
        raise DeviceOpenError(f"cannot open {what}")
    if o.device is not None:
        if o.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*o.fourcc))  # type: ignore[attr-defined]
        if o.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, o.width)
        if o.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, o.height)
        if o.fps:
            cap.set(cv2.CAP_PROP_FPS, o.fps)
        if o.fourcc:
            got = int(cap.get(cv2.CAP_PROP_FOURCC))
            name = "".join(chr((got >> 8 * i) & 0xFF) for i in range(4))
            if got and name != o.fourcc:
                cap.release()
                raise DeviceOpenError(f"{o.device} does not deliver pixel format "
                                      f"{o.fourcc!r} (it gives {name!r})")
    if o.mode == "thermal16":
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)  # keep Y16 raw
    return cap


class CameraDriver(Driver):
    streams = ("frames",)

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        self.opts: CameraOptions = spec.options  # type: ignore[assignment]
        o = self.opts
        size = (o.width, o.height) if o.width and o.height else None
        self._decoder = JpegDecoder(self.name, ENCODING[o.mode], o.side_by_side, size,
                                    self.counters, TimeQuality.HOST)

    def make_decoder(self) -> JpegDecoder:
        if not self.opts.mjpeg_http:
            raise NotImplementedError("only MJPEG camera streams are recorded raw")
        o = self.opts
        size = (o.width, o.height) if o.width and o.height else None
        return JpegDecoder(self.name, ENCODING[o.mode], o.side_by_side, size)

    async def run(self, publish: Publish) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[list[ImageFrame] | BaseException] = asyncio.Queue()
        stop = threading.Event()
        closers: list[Any] = []

        def deliver(item: list[ImageFrame] | BaseException) -> None:
            if not isinstance(item, BaseException) and queue.qsize() >= QUEUE:
                with contextlib.suppress(asyncio.QueueEmpty):
                    queue.get_nowait()
                    self.counters["dropped_lagging"] += 1
            queue.put_nowait(item)

        def hand(item: list[ImageFrame] | BaseException) -> None:
            if not stop.is_set():
                with contextlib.suppress(RuntimeError):  # the loop has closed
                    loop.call_soon_threadsafe(deliver, item)

        target = self._read_mjpeg if self.opts.mjpeg_http else self._read_capture
        if not self.opts.mjpeg_http:  # open on the loop's side so open errors raise here
            closers.append(await loop.run_in_executor(None, open_capture, self.opts))
        worker = threading.Thread(target=self._guard, args=(target, hand, stop, closers),
                                  name=f"camera-{self.name}", daemon=True)
        worker.start()
        try:
            while True:
                try:
                    item = await asyncio.wait_for(queue.get(), self.opts.stall_s)
                except asyncio.TimeoutError:
                    self.counters["stalls"] += 1
                    raise DriverError(f"{self.name}: no frame for {self.opts.stall_s:g} s "
                                      "(camera stalled)") from None
                if isinstance(item, BaseException):
                    raise item
                for frame in item:
                    publish(frame)  # type: ignore[arg-type]
                self.mark_published()
        finally:
            stop.set()
            for c in closers:
                with contextlib.suppress(Exception):
                    (c.release if hasattr(c, "release") else c.close)()

    def _guard(self, target: Any, hand: Any, stop: threading.Event, closers: list[Any]) -> None:
        try:
            target(hand, stop, closers)
        except BaseException as err:  # noqa: BLE001 - everything goes to the loop
            if not stop.is_set():
                hand(err if isinstance(err, DriverError) else
                     DriverError(f"{self.name}: camera read failed: {err!r}"))

    def _read_capture(self, hand: Any, stop: threading.Event, closers: list[Any]) -> None:
        cap: cv2.VideoCapture = closers[0]
        while not stop.is_set():
            ok, img = cap.read()
            t = time.time_ns()
            if not ok:
                if self.opts.file is not None:
                    raise DriverError(f"{self.name}: end of video file {self.opts.file}")
                self.counters["read_failures"] += 1
                time.sleep(0.01)  # a failing device: the stall watchdog decides
                continue
            frames = self._decoder.accept(img, t)
            if frames:
                hand(frames)

    def _read_mjpeg(self, hand: Any, stop: threading.Event, closers: list[Any]) -> None:
        assert self.opts.url is not None
        u = urlsplit(self.opts.url)
        cls = http.client.HTTPSConnection if u.scheme == "https" else http.client.HTTPConnection
        conn = cls(u.hostname or "", u.port, timeout=self.opts.stall_s)
        closers.append(conn)
        try:
            conn.request("GET", (u.path or "/") + (f"?{u.query}" if u.query else ""))
            resp = conn.getresponse()
        except OSError as err:
            raise DeviceOpenError(f"{self.name}: cannot open stream {self.opts.url}: "
                                  f"{err}") from err
        boundary = boundary_of(resp.getheader("Content-Type", ""))
        if resp.status != 200 or boundary is None:
            raise DeviceOpenError(f"{self.name}: {self.opts.url} answered {resp.status} "
                                  f"{resp.getheader('Content-Type')!r}, not an MJPEG stream")
        reader = MjpegReader(resp, boundary)  # type: ignore[arg-type]
        while not stop.is_set():
            try:
                jpeg = reader.next_part()
            except EOFError as err:
                raise DriverError(f"{self.name}: stream {self.opts.url} closed") from err
            except TimeoutError as err:
                raise DriverError(f"{self.name}: no data from {self.opts.url} for "
                                  f"{self.opts.stall_s:g} s (camera stalled)") from err
            t = time.time_ns()
            self.raw("frames", jpeg, t)
            frames = self._decoder.feed("frames", jpeg, t)
            if frames:
                hand(frames)
