"""A simulated camera: renders the scenario world from its mount (camera_render) and serves
the frames as a multipart/x-mixed-replace stream over HTTP on loopback, the way a network
camera does, at its rate on the sim clock.

Modes: ``visual`` (BGR JPEG parts), ``thermal8`` (grey JPEG parts, a fixed-span AGC) and
``thermal16`` (parts of ``Content-Type: image/png``, 16-bit greyscale PNGs of FLIR TLinear
counts, 0.01 K each). Side-by-side stereo renders a second view ``baseline_m`` to starboard
and puts it right of the first.

Timing: frames are rendered at their instants on the sim clock and published
``latency_ms`` later, as a real camera delivers them after exposure, readout and encoding
(each frame is rendered up to a period ahead of its instant, so the rendering time does not
add to it; an instant already past its publication when its turn comes is skipped).
``trigger_aligned`` puts the instants on whole multiples of 1/fps of UTC (aligned to the
second), as a camera hardware-triggered from a PPS-disciplined clock. Every part carries
``X-Timestamp: <UTC ns of the render instant>``. Real network cameras differ here: most
send no capture time at all, some an RTP/ONVIF time of their own unsynchronised clock, so a
driver should trust this header only when configured to (for a triggered camera it knows
the trigger times anyway).
"""

from __future__ import annotations

import asyncio
import functools
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Annotated, Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from simulators.camera_lens import Intrinsics, project
from simulators.camera_render import Render, camera_pose, render_view
from simulators.camera_thermal import ThermalParams
from simulators.clock import SimClock
from simulators.device import SimDevice, SimDeviceSpec
from simulators.world import World

__all__ = ["BOUNDARY", "CameraSim", "CameraSimOptions", "Intrinsics", "Render", "camera_pose",
           "frame_times", "make_camera", "project", "render_view"]

NS = 1_000_000_000
BOUNDARY = "edgeframe"
THERMAL_DEFAULTS = {"width": 640, "height": 512, "fx": 800.0, "fy": 800.0}


def _newer_or_closed(dev: Any, seen: int) -> bool:
    return bool(dev.seq > seen or dev.closed)


def _listen(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"{text!r}: expected host:port (port 0 = any free port)")
    return text


class CameraSimOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    listen: str = Field("127.0.0.1:0", description="HTTP server address (0 = any free port)")
    mode: Literal["visual", "thermal8", "thermal16"] = "visual"
    fps: float = Field(10.0, gt=0, le=120)
    width: int = Field(640, ge=16, le=4096, description="thermal modes default to 640")
    height: int = Field(480, ge=16, le=4096, description="thermal modes default to 512")
    fx: float = Field(500.0, gt=0, description="thermal modes default to 800")
    fy: float = Field(500.0, gt=0, description="thermal modes default to 800")
    cx: float | None = Field(None, description="default: the image centre")
    cy: float | None = None
    k1: float = Field(0.0, description="OpenCV plumb-bob distortion: k1, k2, p1, p2, k3")
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    side_by_side: bool = False
    baseline_m: float = Field(0.12, gt=0, le=5)
    fog_visibility_m: float | None = Field(None, gt=0, description="None: clear air")
    light: Literal["day", "dusk", "night"] | Annotated[float, Field(gt=0, le=1)] = Field(
        "day", description="day, dusk, night or an illuminance factor relative to daylight")
    deck_lights: bool = False
    glare: bool = Field(True, description="sun disc, bloom and veiling glare near the sun")
    sun_azimuth_deg: float = 150.0
    sun_elevation_deg: float = Field(25.0, ge=-10, le=90)
    jpeg_quality: int = Field(90, ge=10, le=100)
    trigger_aligned: bool = Field(False, description="frames on whole multiples of 1/fps UTC")
    latency_ms: float = Field(30.0, ge=0, le=5000, description="render instant to publication")
    ambient_k: float = Field(288.15, gt=200, lt=340, description="air temperature")
    water_k: float = Field(286.15, gt=260, lt=320, description="sea skin temperature")
    sky_zenith_k: float | None = Field(None, gt=150, lt=340, description="default ambient-38")
    sky_horizon_k: float | None = Field(None, gt=150, lt=340, description="default ambient-18")
    engine_k: float = Field(345.0, gt=200, lt=700, description="engines and funnels")
    thermal8_low_k: float = Field(270.0, gt=0, description="thermal8: maps to 0")
    thermal8_high_k: float = Field(350.0, gt=0, description="thermal8: maps to 255")
    netd_k: float = Field(0.0, ge=0, le=2, description="thermal noise, 1 sigma (K)")

    _check_listen = field_validator("listen")(lambda cls, v: _listen(v))

    @model_validator(mode="before")
    @classmethod
    def _thermal_lens(cls, data: Any) -> Any:
        if isinstance(data, dict) and str(data.get("mode", "visual")).startswith("thermal"):
            return {**THERMAL_DEFAULTS, **data}
        return data

    @model_validator(mode="after")
    def _span(self) -> CameraSimOptions:
        if self.thermal8_high_k <= self.thermal8_low_k:
            raise ValueError("thermal8_high_k must be above thermal8_low_k")
        return self

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.width / 2 if self.cx is None else self.cx,
                          self.height / 2 if self.cy is None else self.cy, self.width,
                          self.height, (self.k1, self.k2, self.p1, self.p2, self.k3))

    def thermal(self) -> ThermalParams:
        return ThermalParams(self.ambient_k, self.water_k, self.sky_horizon_k, self.sky_zenith_k,
                             self.engine_k, self.thermal8_low_k, self.thermal8_high_k,
                             self.netd_k)


def frame_times(t0_ns: int, fps: float, aligned: bool) -> Iterator[int]:
    """Render instants from ``t0_ns`` on: every 1/fps from t0, or (``aligned``) the UTC
    instants n/fps (integer n, rounded to the ns) from the first at or after t0."""
    if not aligned:
        k = 0
        while True:
            yield t0_ns + round(k * NS / fps)
            k += 1
    rate = Fraction(fps).limit_denominator(1000)
    p, q = rate.numerator, rate.denominator  # fps = p / q; t_n = n * NS * q / p

    def at(n: int) -> int:
        return (2 * n * NS * q + p) // (2 * p)  # rounded half up

    n = -(-t0_ns * p // (NS * q))
    while at(n) < t0_ns:
        n += 1
    while True:
        yield at(n)
        n += 1


@dataclass(frozen=True, eq=False)
class _Frame:
    t_ns: int
    due_ns: int
    payload: bytes
    content_type: str
    views: list[Render]


class _Handler(BaseHTTPRequestHandler):
    device: CameraSim  # set on the subclass the server uses

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - quiet
        pass

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        dev = self.device
        self.send_response(200)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()
        dev.counters["clients"] += 1
        last = dev.seq
        try:
            while True:
                with dev.cond:
                    dev.cond.wait_for(functools.partial(_newer_or_closed, dev, last),
                                      timeout=0.5)
                    if dev.closed:
                        return
                    if dev.seq == last:
                        continue
                    last, (payload, ctype, t_ns) = dev.seq, dev.part
                self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: {ctype}\r\n"
                                 f"Content-Length: {len(payload)}\r\n"
                                 f"X-Timestamp: {t_ns}\r\n\r\n".encode())
                self.wfile.write(payload + b"\r\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            dev.counters["client_disconnects"] += 1


class CameraSim(SimDevice):
    """Renders at ``fps`` on the sim clock; clients of ``url`` get every frame from then on.

    ``last`` holds the views (ground truth) of the last published frame, ``last_t_ns`` its
    render instant."""

    default_target = "127.0.0.1:8080"  # unused: the server listens on options.listen

    def __init__(self, spec: SimDeviceSpec, world: World, clock: SimClock) -> None:
        super().__init__(spec, world, clock)
        o: CameraSimOptions = spec.options  # type: ignore[assignment]
        self.opts = o
        self.intrinsics = o.intrinsics()
        self._thermal = o.thermal()
        self._mount_r = spec.mount.rotation()
        self._mount_t = spec.mount.translation()
        self.cond = threading.Condition()
        self.seq = 0
        self.part: tuple[bytes, str, int] = (b"", "image/jpeg", 0)
        self.closed = False
        self.last: list[Render] = []
        self.last_t_ns: int | None = None
        self._server: ThreadingHTTPServer | None = None
        self._bound: tuple[str, int] | None = None  # the address served last

    @property
    def url(self) -> str:
        self.serve()
        return f"http://{self.address[0]}:{self.address[1]}/stream"

    def serve(self) -> None:
        """Start the HTTP server (idempotent); ``address`` becomes the bound address."""
        if self._server is not None:
            return
        with self.cond:
            self.closed = False
        host, _, port = (self.spec.target or self.opts.listen).rpartition(":")
        if self._bound is not None and int(port) == 0:
            host, port = self._bound[0], str(self._bound[1])  # back where clients look
        handler = type("Handler", (_Handler,), {"device": self})
        self._server = ThreadingHTTPServer((host, int(port)), handler)
        self._server.daemon_threads = True
        self.address = self._bound = self._server.server_address[:2]  # type: ignore[assignment]
        threading.Thread(target=self._server.serve_forever, name=f"camsim-{self.name}",
                         daemon=True).start()

    def close(self) -> None:
        """Shut the HTTP server and end every client's stream, as a camera that loses power
        or its network; :meth:`serve` (or ``run``) serves again on the same address."""
        with self.cond:
            self.closed = True
            self.cond.notify_all()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def render(self, t_ns: int) -> list[Render]:
        """The frame at ``t_ns``: one view, or left and right for side-by-side stereo."""
        o = self.opts
        offsets = [np.zeros(3)] + ([np.array([0.0, o.baseline_m, 0.0])]
                                   if o.side_by_side else [])
        views = []
        for i, off in enumerate(offsets):
            centre, rot = camera_pose(self.world, t_ns, self._mount_r,
                                      self._mount_t + self._mount_r @ off)
            views.append(render_view(
                self.world, t_ns, centre, rot, self.intrinsics, o.fog_visibility_m,
                o.sun_azimuth_deg, o.sun_elevation_deg, mode=o.mode, light=o.light,
                glare=o.glare, deck_lights=o.deck_lights, thermal=self._thermal,
                seed=(self.world.scenario.seed, max(int(t_ns), 0), i)))
        return views

    def encode(self, views: list[Render]) -> tuple[bytes, str] | None:
        """The wire payload of a frame and its content type (None if encoding failed)."""
        img = np.concatenate([v.image for v in views], axis=1)
        if self.opts.mode == "thermal16":
            ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            return (buf.tobytes(), "image/png") if ok else None
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.opts.jpeg_quality])
        return (buf.tobytes(), "image/jpeg") if ok else None

    def publish(self, payload: bytes, *, t_ns: int | None = None,
                content_type: str | None = None) -> None:
        """Send ``payload`` as the next part (tests use it to send corrupt bytes); ``t_ns``
        goes into X-Timestamp (default: now on the sim clock)."""
        ctype = content_type or ("image/png" if self.opts.mode == "thermal16" else "image/jpeg")
        stamp = self.clock.now_ns() if t_ns is None else int(t_ns)
        with self.cond:
            self.part = (payload, ctype, stamp)
            self.seq += 1
            self.cond.notify_all()
        self.counters["frames"] += 1
        self.counters["bytes"] += len(payload)

    def _make_frame(self, t_ns: int, due_ns: int) -> _Frame | None:
        views = self.render(t_ns)
        enc = self.encode(views)
        if enc is None:
            self.counters["encode_errors"] += 1
            return None
        return _Frame(t_ns, due_ns, enc[0], enc[1], views)

    async def _deliver(self, f: _Frame) -> None:
        await self.clock.sleep_until(f.due_ns)
        self.last, self.last_t_ns = f.views, f.t_ns
        self.publish(f.payload, t_ns=f.t_ns, content_type=f.content_type)

    async def run(self) -> None:
        """Render each frame up to a period ahead of its instant (the world is a function of
        time) and publish it at instant + latency: the delay a client sees is the camera's
        latency, not this process's rendering time, as long as a render fits in a period."""
        self.serve()
        latency = round(self.opts.latency_ms * 1e6)
        lead = round(NS / self.opts.fps)
        ready: asyncio.Queue[_Frame | None] = asyncio.Queue(maxsize=2)
        k = 0

        async def render_ahead() -> None:
            nonlocal k
            for t in frame_times(self.clock.now_ns(), self.opts.fps, self.opts.trigger_aligned):
                await self.clock.sleep_until(t - lead)
                k += 1
                if self.clock.now_ns() > t + latency:  # behind: skip, as a camera drops a frame
                    self.counters["skipped_late"] += 1
                    continue
                frame = await asyncio.to_thread(self._make_frame, t, t + latency)  # loop free
                if frame is not None:
                    await ready.put(frame)

        renderer = asyncio.create_task(render_ahead())
        try:
            while True:
                getter = asyncio.ensure_future(ready.get())
                await asyncio.wait({getter, renderer}, return_when=asyncio.FIRST_COMPLETED)
                if not getter.done():  # the renderer failed: its error ends the device
                    getter.cancel()
                    await renderer
                frame = getter.result()
                if frame is not None:
                    await self._deliver(frame)
        finally:
            renderer.cancel()
            await asyncio.gather(renderer, return_exceptions=True)
            self.counters["sim_frames"] = k

    def status(self) -> dict[str, Any]:
        return {**super().status(), "url": self.url if self._server else None,
                "mode": self.opts.mode}


def make_camera(spec: SimDeviceSpec, world: World, clock: SimClock) -> CameraSim:
    return CameraSim(spec, world, clock)

