"""A simulated camera: renders the scenario world from its mount with pinhole intrinsics and
serves the frames as an MJPEG stream (multipart/x-mixed-replace over HTTP) on loopback, the
way a network camera does, at its rate on the sim clock.

The picture: a sky gradient, a sea with wave texture and sun glint, every target's solids
(boxes; cylinders as their bounding boxes) as flat-shaded polygons, z-buffered per pixel, and
optional fog that blends to grey with distance. Per-pixel ground truth is kept with every
render: ``depth`` is the distance along the optical axis (m, inf for sky) and ``mask`` the
target index (-1 for sea and sky). Side-by-side stereo renders a second view ``baseline_m``
to starboard and puts it right of the first. Darkness, glare, lens distortion and thermal
rendering are not done yet.
"""

from __future__ import annotations

import asyncio
import functools
import math
import threading
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from simulators.clock import SimClock
from simulators.device import SimDevice, SimDeviceSpec
from simulators.world import World, attitude_matrix

NS = 1_000_000_000
BOUNDARY = "edgeframe"
SEA = np.array([95.0, 70.0, 30.0])  # BGR
SKY_TOP, SKY_HORIZON = np.array([200.0, 140.0, 80.0]), np.array([235.0, 215.0, 200.0])
FOG_GREY = np.array([190.0, 190.0, 190.0])
CLASS_COLOUR = {"motor_boat": (230, 230, 235), "sailing_boat": (240, 240, 240),
                "ship": (40, 40, 160), "buoy": (20, 90, 240), "quay": (120, 130, 135)}
# box faces as corner indices (corners: bit 0 = +x, bit 1 = +y, bit 2 = +z of the box frame)
FACES = ((0, 2, 6, 4), (1, 3, 7, 5), (0, 1, 5, 4), (2, 3, 7, 6), (0, 1, 3, 2), (4, 5, 7, 6))
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]],
                        dtype=np.float64)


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
    fps: float = Field(10.0, gt=0, le=120)
    width: int = Field(640, ge=16, le=4096)
    height: int = Field(480, ge=16, le=4096)
    fx: float = Field(500.0, gt=0)
    fy: float = Field(500.0, gt=0)
    cx: float | None = Field(None, description="default: the image centre")
    cy: float | None = None
    side_by_side: bool = False
    baseline_m: float = Field(0.12, gt=0, le=5)
    fog_visibility_m: float | None = Field(None, gt=0, description="None: clear air")
    sun_azimuth_deg: float = 150.0
    sun_elevation_deg: float = Field(25.0, ge=-10, le=90)
    jpeg_quality: int = Field(90, ge=10, le=100)

    _check_listen = field_validator("listen")(lambda cls, v: _listen(v))


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass(frozen=True, eq=False)
class Render:
    """One view: BGR image, z-depth (float32 m, inf = sky) and target mask (int16, -1)."""

    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


def camera_pose(world: World, t_ns: int, mount_r: np.ndarray, mount_t: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(camera centre in NED, rotation camera FRD -> NED) at ``t_ns``."""
    st = world.own_state(t_ns)
    att = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    return st["ned"] + att @ mount_t, att @ mount_r


def project(points_ned: np.ndarray, centre: np.ndarray, rot: np.ndarray,
            k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection: (N, 2) pixel coordinates and (N,) z-depth of NED points."""
    p = (np.asarray(points_ned, dtype=np.float64) - centre) @ rot  # camera FRD
    z = p[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([k.cx + k.fx * p[:, 1] / z, k.cy + k.fy * p[:, 2] / z], axis=-1)
    return uv, z


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def render_view(world: World, t_ns: int, centre: np.ndarray, rot: np.ndarray,
                k: Intrinsics, fog_m: float | None = None, sun_az_deg: float = 150.0,
                sun_el_deg: float = 25.0) -> Render:
    """The world seen from a camera at ``centre`` (NED) with orientation ``rot``."""
    h, w = k.height, k.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([np.ones_like(u), (u - k.cx) / k.fx, (v - k.cy) / k.fy], axis=-1) @ rot.T
    norm = np.linalg.norm(rays, axis=-1)  # metres per metre of z-depth
    az, el = math.radians(sun_az_deg), math.radians(sun_el_deg)
    sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
    # sky: a gradient by elevation
    elev = np.clip(-rays[..., 2] / norm, 0.0, 1.0)[..., None]
    img = SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * np.sqrt(elev)
    depth = np.full((h, w), np.inf)
    mask = np.full((h, w), -1, dtype=np.int16)
    # sea: the plane d = 0, textured with two wave trains, and the sun's glint
    sea = rays[..., 2] > 1e-9
    s = np.where(sea, -centre[2] / np.where(sea, rays[..., 2], 1.0), np.inf)
    sea &= s > 0
    if np.any(sea):
        ts = world.seconds(t_ns)
        n = centre[0] + s[sea] * rays[..., 0][sea]
        e = centre[1] + s[sea] * rays[..., 1][sea]
        wave = 0.6 * np.sin(0.5 * n + 0.2 * e - 1.3 * ts) + 0.4 * np.sin(0.9 * e - 0.3 * n + ts)
        slope = 0.08 * wave
        refl = rays[sea] / norm[sea, None]
        refl[:, 2] = -refl[:, 2]
        refl[:, 0] += slope
        glint = np.clip(_unit(refl) @ -sun, 0.0, 1.0) ** 200 * 255.0
        img[sea] = SEA * (1.0 + 0.25 * wave[:, None]) + glint[:, None]
        depth[sea] = s[sea]
    scene = world.scene(t_ns)
    boxes = [(r[:3], r[3:6], r[6], int(r[9])) for r in scene.boxes]
    boxes += [(r[:3], np.array([r[4], r[4], r[3]]), 0.0, int(r[7])) for r in scene.cylinders]
    corner_bits = np.array([[(i >> b) & 1 for b in range(3)] for i in range(8)]) * 2.0 - 1.0
    for c, half, yaw, label in boxes:
        cy_, sy_ = math.cos(yaw), math.sin(yaw)
        rz = np.array([[cy_, -sy_, 0.0], [sy_, cy_, 0.0], [0.0, 0.0, 1.0]])
        corners = c + (corner_bits * half) @ rz.T
        uv, z = project(corners, centre, rot, k)
        colour = np.array(CLASS_COLOUR[world.targets[label].cls], dtype=np.float64)
        for face, nrm in zip(FACES, FACE_NORMALS @ rz.T, strict=True):
            p0 = corners[face[0]]
            facing = nrm @ (p0 - centre)
            if facing >= 0 or np.any(z[list(face)] < 0.05):
                continue  # back face, or crossing the image plane (not clipped: dropped)
            poly = uv[list(face)]
            x0, y0 = np.floor(poly.min(axis=0)).astype(int)
            x1, y1 = np.ceil(poly.max(axis=0)).astype(int)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1 + 1, w), min(y1 + 1, h)
            if x0 >= x1 or y0 >= y1:
                continue
            sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
            pts = np.round((poly - [x0, y0]) * 16).astype(np.int32)
            cv2.fillConvexPoly(sub, pts, 1, lineType=cv2.LINE_8, shift=4)
            ys, xs = np.nonzero(sub)
            ys, xs = ys + y0, xs + x0
            d = rays[ys, xs] @ nrm
            sface = facing / d
            near = sface < depth[ys, xs]
            ys, xs, sface = ys[near], xs[near], sface[near]
            depth[ys, xs] = sface
            mask[ys, xs] = label
            hit_d = centre[2] + sface * rays[ys, xs, 2]
            shade = 0.45 + 0.55 * max(0.0, float(-nrm @ sun))
            band = np.where(hit_d > -0.3, 0.55, 1.0)  # a dark boot-top at the waterline
            grain = 1.0 + 0.06 * np.sin(3.0 * hit_d)  # plating
            img[ys, xs] = colour * (shade * band * grain)[:, None]
    if fog_m is not None:
        trans = np.exp(-3.912 * depth * norm / fog_m)[..., None]
        img = img * trans + FOG_GREY * (1.0 - trans)
    return Render(np.clip(img, 0, 255).astype(np.uint8), depth.astype(np.float32), mask)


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
                    last, payload = dev.seq, dev.jpeg
                self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                 f"Content-Length: {len(payload)}\r\n\r\n".encode())
                self.wfile.write(payload + b"\r\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            dev.counters["client_disconnects"] += 1


class CameraSim(SimDevice):
    """Renders at ``fps`` on the sim clock; clients of ``url`` get every frame from then on."""

    default_target = "127.0.0.1:8080"  # unused: the server listens on options.listen

    def __init__(self, spec: SimDeviceSpec, world: World, clock: SimClock) -> None:
        super().__init__(spec, world, clock)
        o: CameraSimOptions = spec.options  # type: ignore[assignment]
        self.opts = o
        self.intrinsics = Intrinsics(o.fx, o.fy, o.width / 2 if o.cx is None else o.cx,
                                     o.height / 2 if o.cy is None else o.cy, o.width, o.height)
        self._mount_r = spec.mount.rotation()
        self._mount_t = spec.mount.translation()
        self.cond = threading.Condition()
        self.seq = 0
        self.jpeg = b""
        self.closed = False
        self.last: list[Render] = []  # the views of the last frame (ground truth)
        self._server: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        self.serve()
        return f"http://{self.address[0]}:{self.address[1]}/stream"

    def serve(self) -> None:
        """Start the HTTP server (idempotent); ``address`` becomes the bound address."""
        if self._server is not None:
            return
        host, _, port = (self.spec.target or self.opts.listen).rpartition(":")
        handler = type("Handler", (_Handler,), {"device": self})
        self._server = ThreadingHTTPServer((host, int(port)), handler)
        self._server.daemon_threads = True
        self.address = self._server.server_address[:2]  # type: ignore[assignment]
        threading.Thread(target=self._server.serve_forever, name=f"camsim-{self.name}",
                         daemon=True).start()

    def close(self) -> None:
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
        for off in offsets:
            centre, rot = camera_pose(self.world, t_ns, self._mount_r,
                                      self._mount_t + self._mount_r @ off)
            views.append(render_view(self.world, t_ns, centre, rot, self.intrinsics,
                                     o.fog_visibility_m, o.sun_azimuth_deg,
                                     o.sun_elevation_deg))
        return views

    def publish(self, payload: bytes) -> None:
        """Send ``payload`` as the next part (tests use it to send corrupt bytes)."""
        with self.cond:
            self.jpeg = payload
            self.seq += 1
            self.cond.notify_all()
        self.counters["frames"] += 1
        self.counters["bytes"] += len(payload)

    async def run(self) -> None:
        self.serve()
        period = NS / self.opts.fps
        t0 = self.clock.now_ns()
        k = 0
        try:
            while True:
                t = t0 + round(k * period)
                await self.clock.sleep_until(t)
                views = await asyncio.to_thread(self.render, t)  # keep the loop free
                self.last = views
                img = np.concatenate([v.image for v in views], axis=1)
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY,
                                                     self.opts.jpeg_quality])
                if ok:
                    self.publish(buf.tobytes())
                k += 1
                await asyncio.sleep(0)
        finally:
            self.counters["sim_frames"] = k

    def status(self) -> dict[str, Any]:
        return {**super().status(), "url": self.url if self._server else None}


def make_camera(spec: SimDeviceSpec, world: World, clock: SimClock) -> CameraSim:
    return CameraSim(spec, world, clock)
