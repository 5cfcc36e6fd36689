"""A simulated Ouster OS1/OS2: ray-casts the world with its metadata's beam angles and sends
real lidar packets (LEGACY or RNG19_RFL8_SIG16_NIR16) and LEGACY IMU packets over UDP; it
answers the HTTP API (simulators.ouster_http) on loopback.

Layouts, the XYZ formula and the timestamp modes are those of lidar-formats.md section 1.
Pixel (beam i, column c) is cast along the ray ``off' + r * dir'`` of the SDK formula, so a
decoder using it puts range r (mm) back on the hit. Column c of frame k fires at
``anchor + k * P + c * P // W`` (P the frame period, anchor the last (re)initialisation);
every beam of a column fires at once with encoder count ``c * 90112 / W``: the image on the
wire is staggered. The native sensor frame is x forward, y left, z up; the mount takes its
FRD form (x, -y, -z) into the body frame. Packet times follow ``timestamp_mode``: the
internal oscillator counts from power-on, a sync pulse with NMEA gives UTC plus
``nmea_leap_seconds``, PTP gives the grandmaster's time (TAI, UTC + 37 s, by default).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from edge.udp import parse_hostport
from simulators import lidar_physics as phys
from simulators import scan_pose
from simulators.clock import SimClock
from simulators.device import SimDevice, SimDeviceSpec, UdpSender
from simulators.ouster_http import (
    COLUMNS_PER_PACKET,
    MODES,
    NS,
    OusterHttpServer,
    SensorModel,
    builtin_model,
    check_param,
    default_params,
    fw_major,
    load_model,
)
from simulators.ouster_packets import MAX_RANGE_MM, encode_imu, encode_lidar
from simulators.raycast import SPRAY, WATER, cast, spray_band, water_returns
from simulators.world import World, attitude_matrix

G0 = 9.80665
FLU_FRD = np.diag([1.0, -1.0, -1.0])  # Ouster sensor frame <-> its FRD form (self-inverse)
LidarMode = Literal["512x10", "512x20", "1024x10", "1024x20", "2048x10", "4096x5"]
Profile = Literal["LEGACY", "RNG19_RFL8_SIG16_NIR16"]  # the profiles the simulator sends
TimestampMode = Literal["TIME_FROM_INTERNAL_OSC", "TIME_FROM_SYNC_PULSE_IN",
                        "TIME_FROM_PTP_1588"]


def beam_rays(model: SensorModel, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(origins m, unit directions), each (w, h, 3), in the Ouster sensor frame: the SDK's
    ``off'`` and ``dir'`` (xyzlut.cpp), so ``P = r * 0.001 * dir + origin`` for r in mm."""
    te = 2 * np.pi - 2 * np.pi * np.arange(w)[:, None] / w
    ta = -np.radians(model.azimuth_deg)[None, :]
    phi = np.radians(model.altitude_deg)[None, :]
    b = model.beam_to_lidar
    n = float(b[0, 3])
    n_e = n if b[2, 3] == 0 else math.hypot(b[0, 3], b[2, 3])
    d = np.stack(np.broadcast_arrays(np.cos(te + ta) * np.cos(phi),
                                     np.sin(te + ta) * np.cos(phi), np.sin(phi)), axis=-1)
    off = np.stack(np.broadcast_arrays(np.cos(te) * n - d[..., 0] * n_e,
                                       np.sin(te) * n - d[..., 1] * n_e,
                                       -d[..., 2] * n_e + b[2, 3]), axis=-1)
    r, t = model.lidar_to_sensor[:3, :3], model.lidar_to_sensor[:3, 3]
    return (off @ r.T + t) * 0.001, d @ r.T


# --- the device --------------------------------------------------------------------------------

def _hostport0(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"{text!r}: expected host:port (port 0 = any free port)")
    return text


MAX_LAG_NS = 250_000_000  # rendering this far behind the clock skips frames

class OusterSimOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    model: Literal["OS1-128", "OS1-64", "OS1-32", "OS2-128"] = "OS1-64"
    metadata: Path | None = Field(
        None, description="metadata JSON (flat or nested): its beams, transforms and identity")
    lidar_mode: LidarMode = "1024x10"
    udp_profile_lidar: Profile = "RNG19_RFL8_SIG16_NIR16"
    imu_target: str | None = Field("127.0.0.1:7503", description="None: no IMU packets")
    http: str | None = Field("127.0.0.1:0", description="HTTP API address; None: no API")
    firmware: str = Field("v3.1.0", pattern=r"^v\d+\.\d+\.\d+$",
                          description="fw >= 3 writes the CRC-64 footer, fw 2 a placeholder")
    timestamp_mode: TimestampMode = "TIME_FROM_INTERNAL_OSC"
    nmea_leap_seconds: int = Field(0, ge=0, le=100)
    ptp_utc_offset_s: int = Field(37, ge=0, le=100, description="PTP time minus UTC")
    init_id: int | None = Field(None, ge=0, lt=1 << 24)
    prod_sn: int | None = Field(None, ge=0, lt=1 << 40)
    uptime_s: float = Field(60.0, ge=1.0, description="powered on this long before start")
    reinit_s: float = Field(1.0, ge=0, le=30, description="silence after a reinitialisation")
    max_range_m: float = Field(200.0, gt=0, le=1000)
    min_range_m: float = Field(0.3, ge=0)
    range_noise_m: float = Field(0.01, ge=0)
    beam_divergence_deg: float | None = Field(
        None, ge=0, le=2, description="FWHM; None: the product's (lidar_physics.PRODUCTS)")
    imu_rate_hz: float = Field(100.0, ge=1, le=1000)
    burst_ms: float = Field(5.0, gt=0, le=100, description="packets are sent in bursts this long")
    source_port: int = Field(0, ge=0, le=65535)
    seed: int | None = None

    @field_validator("imu_target", "http")
    @classmethod
    def _address(cls, v: str | None, info: Any) -> str | None:
        if v is not None:
            (_hostport0 if info.field_name == "http" else parse_hostport)(v)
        return v


@dataclass(frozen=True)
class Snapshot:
    """The active configuration: frames are rendered against one of these."""

    gen: int
    params: dict[str, Any]
    anchor_ns: int  # sim time of the last (re)initialisation: frame 0 starts here
    init_id: int

    @property
    def mode(self) -> tuple[int, int]:
        return MODES[self.params["lidar_mode"]]

    @property
    def period_ns(self) -> int:
        return NS // self.mode[1]


@dataclass(frozen=True)
class OusterFrame:
    k: int
    gen: int
    packets: np.ndarray  # (n, size) uint8
    ready_ns: np.ndarray  # (n,) sim time each packet is complete
    imu_packets: np.ndarray  # (m, 48) uint8
    imu_ready_ns: np.ndarray
    col_ns: np.ndarray  # (W,) sim UTC of every column
    range_mm: np.ndarray  # (H, W) staggered, as on the wire
    label: np.ndarray  # (H, W) target index, WATER, SPRAY or NO_HIT
    render_s: float


class OusterSim(SimDevice):
    default_target = "127.0.0.1:7502"

    def __init__(self, spec: SimDeviceSpec, world: World, clock: SimClock) -> None:
        super().__init__(spec, world, clock)
        o: OusterSimOptions = spec.options  # type: ignore[assignment]
        self.opts = o
        self.model = load_model(o.metadata) if o.metadata is not None else builtin_model(o.model)
        self.firmware, self.fw_major = o.firmware, fw_major(o.firmware)
        self.seed = world.scenario.seed if o.seed is None else o.seed
        self.prod_sn = next(v for v in (o.prod_sn, self.model.prod_sn, 992_300_000_100) if
                            v is not None)
        init_id = next(v for v in (o.init_id, self.model.init_id,
                                   (self.seed * 7919 + 5_431_293) % (1 << 24)) if v is not None)
        self.power_on_ns = clock.start_ns - int(o.uptime_s * NS)
        imu_port = parse_hostport(o.imu_target)[1] if o.imu_target else 7503
        params = default_params(o.lidar_mode, o.udp_profile_lidar, o.timestamp_mode,
                                self.address[0], self.address[1], imu_port,
                                o.imu_target is not None, o.nmea_leap_seconds)
        self._lock = threading.Lock()
        self._snap = Snapshot(0, params, self.power_on_ns, init_id)
        self._staged = dict(params)
        self._r_sb = spec.mount.rotation() @ FLU_FRD  # Ouster sensor frame -> body
        self._t_sb = spec.mount.translation()
        self._imu_lever = self._t_sb + self._r_sb @ (self.model.imu_to_sensor[:3, 3] * 1e-3)
        self._body_to_imu = self.model.imu_to_sensor[:3, :3].T @ self._r_sb.T
        self._refl = world.reflectivity()
        self._surf = world.surfaces()
        # the product line the metadata names (OS-1-64, OS-2-128, ...) sets the link budget
        line = self.model.prod_line.replace("OS-", "OS")
        line = "OS2-128" if line.startswith("OS2") else (  # every OS1 has the OS1's budget
            "OS1-32" if line.startswith("OS1") and self.model.h <= 32 else "OS1-64")
        self.product = phys.PRODUCTS[line]
        self._alpha = phys.extinction(world.scenario.visibility_m)
        self.divergence_deg = (self.product.divergence_deg if o.beam_divergence_deg is None
                               else o.beam_divergence_deg)
        self._rays: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.http: OusterHttpServer | None = None
        self.render_ms: list[float] = []

    # --- configuration (called from the HTTP thread too) ---------------------------------------
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snap

    def staged_params(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._staged)

    def configure(self, changes: dict[str, Any], reinit: bool = True) -> None:
        """Stage ``changes`` (all or none; ValueError when one is bad), then, with
        ``reinit``, make the staged config active: a new init_id, and frames (counted from
        0 again) after ``reinit_s`` of silence."""
        with self._lock:
            staged = dict(self._staged)
            for key, value in changes.items():
                staged[key] = check_param(key, value, staged)
            self._staged = staged
            if reinit:
                s = self._snap
                now = self.clock.now_ns() + int(self.opts.reinit_s * NS)
                anchor = -(-now // 1_000_000) * 1_000_000
                self._snap = Snapshot(s.gen + 1, dict(staged), anchor, (s.init_id + 1) % (1 << 24))

    def sensor_time_ns(self, params: dict[str, Any], t_ns: int | None = None) -> int:
        """The sensor's clock at sim time ``t_ns`` (default now) in a config's timestamp mode."""
        t = self.clock.now_ns() if t_ns is None else t_ns
        return t + self._time_offset(params)

    def _time_offset(self, params: dict[str, Any]) -> int:
        mode = params["timestamp_mode"]
        if mode == "TIME_FROM_PTP_1588":
            return self.opts.ptp_utc_offset_s * NS
        if mode == "TIME_FROM_SYNC_PULSE_IN":
            if params["multipurpose_io_mode"] == "INPUT_NMEA_UART":
                return int(params["nmea_leap_seconds"]) * NS
            return -(-self.power_on_ns // NS) * NS  # PPS pulses counted since power-up
        return -self.power_on_ns

    # --- rendering (pure; runs in a worker thread) --------------------------------------------
    def rays_body(self, w: int) -> tuple[np.ndarray, np.ndarray]:
        if w not in self._rays:
            o, d = beam_rays(self.model, w)
            self._rays[w] = (o @ self._r_sb.T + self._t_sb, d @ self._r_sb.T)
        return self._rays[w]

    def render_frame(self, k: int, snap: Snapshot | None = None) -> OusterFrame:
        w0 = time.perf_counter()
        s = snap or self.snapshot()
        p, (w, _), period, h = s.params, s.mode, s.period_ns, self.model.h
        col_ns = s.anchor_ns + k * period + (np.arange(w, dtype=np.int64) * period) // w
        o_b, d_b = self.rays_body(w)
        st = scan_pose.own_states(self.world, col_ns)
        r_att = scan_pose.attitudes(st)
        d_ned = scan_pose.rotate(r_att, d_b).reshape(-1, 3)
        o_ned = (scan_pose.rotate(r_att, o_b) + st["ned"][:, None, :]).reshape(-1, 3)
        t_ref = int(col_ns[0])
        dt = np.repeat((col_ns - t_ref) / 1e9, h)
        gen = np.random.default_rng((self.seed, s.gen, k, 0x0517))
        wp = self.world.scenario.water
        echo = water_returns(d_ned[:, 2], wp.return_probability, wp.falloff, gen)
        scene = self.world.scene(t_ref)
        beams, near = phys.beam_directions(o_ned, d_ned, scene, dt, self.divergence_deg, gen,
                                           echo)
        hits = cast(o_ned, beams, scene, dt, max_range=self.opts.max_range_m,
                    water_returns=echo, target_rays=near)
        rng, lab, refl = self._returns(hits, o_ned[:, 2], d_ned[:, 2], gen, echo)
        max_m = min(self.opts.max_range_m, MAX_RANGE_MM[p["udp_profile_lidar"]] / 1000)
        ok = np.isfinite(rng) & (rng >= self.opts.min_range_m) & (rng <= max_m)
        r_mm = np.where(ok, np.rint(np.where(ok, rng, 0) * 1000), 0).astype(np.uint32)
        lab = np.where(ok, lab, -1)
        refl = np.where(ok, np.clip(np.rint(refl), 1, 255), 0)
        signal = np.where(ok, np.clip(np.rint(refl * 3e4 / np.maximum(rng, 3.0) ** 2) + 3, 1,
                                      65535), 0)
        nir = np.where(d_ned[:, 2] < 0, 300, 120) + gen.integers(0, 60, len(rng))
        ts = (col_ns + self._time_offset(p)).astype(np.uint64)
        packets = encode_lidar(
            p["udp_profile_lidar"], ts, k, r_mm.reshape(w, h), refl.reshape(w, h),
            signal.reshape(w, h), nir.reshape(w, h), w_frame=w, init_id=s.init_id,
            prod_sn=self.prod_sn, fw_major=self.fw_major)
        ready = col_ns[COLUMNS_PER_PACKET - 1::COLUMNS_PER_PACKET] + period // w
        imu, imu_ready = self.render_imu(t_ref, t_ref + period, s)
        return OusterFrame(k, s.gen, packets, ready, imu, imu_ready, col_ns,
                           r_mm.reshape(w, h).T, lab.reshape(w, h).T, time.perf_counter() - w0)

    def _returns(self, hits: Any, o_down: np.ndarray, d_down: np.ndarray,
                 gen: np.random.Generator, echo: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Range (m, inf = none), label and reflectivity of the single (strongest) return:
        targets strong, the sea sparse and weak, spray droplets near the bow weaker still."""
        rng, lab = hits.range.copy(), hits.label.copy()
        refl = phys.apply_to_hits(self.product, rng, lab, hits.cos_inc, self._refl, self._surf,
                                  self._alpha, gen)
        wat = np.flatnonzero(lab == WATER)
        wp = self.world.scenario.water
        keep = echo[wat]  # drawn before the cast (raycast.water_returns)
        rng[wat[~keep]], lab[wat[~keep]] = np.inf, -1
        refl[wat[keep]] = gen.uniform(wp.intensity[0], wp.intensity[1], int(keep.sum()))
        if self.opts.range_noise_m > 0:
            has = np.isfinite(rng)
            rng[has] += gen.normal(0.0, self.opts.range_noise_m, int(has.sum()))
        sp = self.world.scenario.spray
        if not sp.points_per_frame:
            return rng, lab, refl
        cand, r_lo, r_hi = spray_band(o_down, d_down, rng, sp.height_m, sp.radius_m)
        if cand.size:
            j = gen.choice(cand.size, size=min(sp.points_per_frame, cand.size), replace=False)
            pick = cand[j]
            s_refl = gen.uniform(sp.intensity[0], sp.intensity[1], pick.size)
            wins = ~np.isfinite(rng[pick]) | (s_refl > refl[pick])
            pick, s_refl, j = pick[wins], s_refl[wins], j[wins]
            rng[pick] = gen.uniform(r_lo[j], r_hi[j])
            lab[pick], refl[pick] = SPRAY, s_refl
        return rng, lab, refl

    def render_imu(self, t0: int, t1: int, s: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        """IMU packets measured in [t0, t1): specific force (g, with gravity) and angular rate
        (deg/s) at the IMU, in its axes; accel read 200 us and gyro 400 us after sys_ts."""
        step = NS / self.opts.imu_rate_hz
        j = np.arange(math.ceil((t0 - s.anchor_ns) / step), math.ceil((t1 - s.anchor_ns) / step))
        t = s.anchor_ns + np.rint(j * step).astype(np.int64)
        if s.params["udp_profile_imu"] == "OFF" or not len(t):
            return np.zeros((0, 48), np.uint8), np.zeros(0, np.int64)
        ta, tg, hh = t + 200_000, t + 400_000, 2_000_000
        pos = self.world.point_ned(np.concatenate([ta - hh, ta, ta + hh]), self._imu_lever)
        m = len(t)
        acc = (pos[:m] - 2 * pos[m:2 * m] + pos[2 * m:]) / (hh / NS) ** 2
        st = self.world.own_state(np.concatenate([ta, tg - hh, tg + hh]))
        r = attitude_matrix(st["heading"], st["pitch"], st["roll"])
        f_body = np.einsum("mji,mj->mi", r[:m], acc - [0.0, 0.0, G0])
        rel = np.matmul(np.transpose(r[m:2 * m], (0, 2, 1)), r[2 * m:])
        w_body = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                           rel[:, 1, 0] - rel[:, 0, 1]], axis=-1) / (4 * hh / NS)
        off = self._time_offset(s.params)
        pk = encode_imu((t + off).astype(np.uint64), (ta + off).astype(np.uint64),
                        (tg + off).astype(np.uint64), f_body @ self._body_to_imu.T / G0,
                        np.degrees(w_body @ self._body_to_imu.T))
        return pk, tg + 1_000_000

    # --- the device ------------------------------------------------------------------------------
    def start_http(self) -> None:
        """Bind and serve the HTTP API (idempotent); its address shows in ``status``."""
        if self.http is None and self.opts.http is not None:
            host, _, port = self.opts.http.rpartition(":")
            self.http = OusterHttpServer(self, host, int(port))
            self.http.start()

    def _next_frame(self, k: int, s: Snapshot) -> int:
        """The frame to render next: ``k + 1`` unless rendering has fallen behind the clock;
        then, once ``MAX_LAG_NS`` behind, the first frame it can still send on time (a sensor
        skips, it never lags; ``skipped_late``). Only at real time or slower: faster than that (and in the clock's
        fast mode) every frame is sent, late or not."""
        nxt = k + 1
        if self.clock.fast or self.clock.speed > 1.0:  # faster than real time: a test
            return nxt  # rig wants every frame, late or not
        ahead = int(np.median(self.render_ms) * 1e6) if self.render_ms else 0
        late = self.clock.now_ns() + ahead - (s.anchor_ns + nxt * s.period_ns)
        if late > MAX_LAG_NS:  # a passing spike (a settings change) is sent late, whole
            skip = -(-late // s.period_ns)
            self.counters["skipped_late"] += int(skip)
            nxt += int(skip)
        return nxt

    def first_frame(self, s: Snapshot) -> int:
        return max(0, -(-(self.clock.now_ns() - s.anchor_ns) // s.period_ns))

    async def run(self) -> None:
        self.clock.join()
        self.start_http()
        lidar = UdpSender(self.address, self.counters, self.opts.source_port)
        imu = UdpSender(self.address, self.counters, self.opts.source_port)
        await lidar.open()
        await imu.open()
        s = self.snapshot()
        k = self.first_frame(s)
        pending = asyncio.ensure_future(asyncio.to_thread(self.render_frame, k, s))
        try:
            while True:
                frame = await pending
                if self.snapshot().gen != s.gen:  # reinitialised: start again in the new mode
                    s = self.snapshot()
                    k = self.first_frame(s)
                    pending = asyncio.ensure_future(asyncio.to_thread(self.render_frame, k, s))
                    continue
                self.render_ms = (self.render_ms + [frame.render_s * 1e3])[-50:]
                k = self._next_frame(k, s)
                pending = asyncio.ensure_future(asyncio.to_thread(self.render_frame, k, s))
                p = s.params
                lidar.address = (p["udp_dest"], p["udp_port_lidar"])
                imu.address = (p["udp_dest"], p["udp_port_imu"])
                if p["operating_mode"] == "NORMAL":
                    await self._send(frame, lidar, imu)
                    self.counters["frames"] += 1
                else:
                    await self.clock.sleep_until(int(frame.ready_ns[-1]))
        finally:
            pending.cancel()
            lidar.close()
            imu.close()
            if self.http is not None:
                self.http.stop()
                self.http = None

    async def _send(self, frame: OusterFrame, lidar: UdpSender, imu: UdpSender) -> None:
        """Lidar and IMU packets in time order, in bursts of ``burst_ms``, each burst once its
        last packet is complete; a reinitialisation cuts the frame short."""
        if self.clock.now_ns() - int(frame.ready_ns[0]) > frame.ready_ns[-1] - frame.col_ns[0]:
            self.counters["late_frames"] += 1  # rendering does not keep up with this speed
        times = np.concatenate([frame.ready_ns, frame.imu_ready_ns])
        order = np.argsort(times, kind="stable")
        times, n_lidar = times[order], len(frame.ready_ns)
        burst, start = int(self.opts.burst_ms * 1e6), 0
        while start < len(order):
            end = int(np.searchsorted(times, times[start] + burst, "right"))
            await self.clock.sleep_until(int(times[end - 1]))
            if self.snapshot().gen != frame.gen:
                return
            idx = order[start:end]
            lid, im = idx[idx < n_lidar], idx[idx >= n_lidar] - n_lidar
            lidar.send(bytes(row) for row in frame.packets[lid])
            imu.send(bytes(row) for row in frame.imu_packets[im])
            self.counters["packets"] += len(lid)
            self.counters["imu_packets"] += len(im)
            start = end

    def status(self) -> dict[str, Any]:
        s = self.snapshot()
        out: dict[str, Any] = dict(super().status())
        p = s.params
        out.update(target=f"{p['udp_dest']}:{p['udp_port_lidar']}", lidar_mode=p["lidar_mode"],
                   profile=p["udp_profile_lidar"], init_id=s.init_id)
        if self.http is not None:
            out["http"] = "{}:{}".format(*self.http.address)
        if self.render_ms:
            out["render_ms_mean"] = round(float(np.mean(self.render_ms)), 2)
        return out


def make_ouster(spec: SimDeviceSpec, world: World, clock: SimClock) -> OusterSim:
    return OusterSim(spec, world, clock)
