"""A simulated Hesai Pandar XT32: ray-casts the world and sends real 1080-byte packets.

Point-cloud protocol 6.1 (see shared/reference/lidar-formats.md section 2). One firing every
50 us: 2000 firings per revolution at 600 rpm (0.18 deg), 1000 at 1200 rpm (0.36 deg). A
single-return packet holds 8 firings, a dual-return packet 4 (block pairs share an
azimuth: even block = last return, odd block = strongest). The packet time T is the start
of the packet's last firing, so a decoder using
``t = T + 5632 - 50000 * ((7 - b) // n_ret) + 368 + 1512 * c`` (ns) gets each point's
simulated firing time back.

Like the real sensor it also sends a 512-byte GPS packet every second (a $GPRMC of the
own ship and the PPS lock flag) to ``gps_target``, and answers PTC commands on TCP
(``ptc_listen``; port 0 picks a free one, shown in the status): the calibration file,
config, status, and the spin-rate, return-mode, clock-source, sync-angle, standby and
destination setters. New settings take effect at the next revolution the simulator renders.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from edge.udp import parse_hostport
from simulators import lidar_physics as phys
from simulators import scan_pose
from simulators.clock import SimClock
from simulators.device import SimDevice, SimDeviceSpec, UdpSender
from simulators.hesai_xt32_control import (
    PtcServer,
    Xt32Control,
    calibration_csv,
    parse_listen,
    send_gps_packets,
)
from simulators.raycast import SPRAY, WATER, cast, spray_band, water_returns
from simulators.world import World

PACKET_SIZE = 1080
NS = 1_000_000_000
FIRING_NS = 50_000
RETURN_MODES = {"strongest": 0x37, "last": 0x38, "dual": 0x39}
NOMINAL_ELEVATION = np.arange(15.0, -17.0, -1.0)  # channel 1 = +15 deg ... channel 32 = -16

_UNIT = np.dtype([("distance", "<u2"), ("reflectivity", "u1"), ("reserved", "u1")])
_BLOCK = np.dtype([("azimuth", "<u2"), ("units", _UNIT, (32,))])
PACKET_DTYPE = np.dtype([
    ("sop", "u1", (2,)), ("protocol", "u1", (2,)), ("reserved0", "u1", (2,)),
    ("laser_num", "u1"), ("block_num", "u1"), ("first_block_return", "u1"),
    ("dis_unit", "u1"), ("return_num", "u1"), ("flags", "u1"),
    ("blocks", _BLOCK, (8,)),
    ("reserved1", "u1", (9,)), ("shutdown", "u1"), ("return_mode", "u1"),
    ("motor_speed", "<u2"), ("utc", "u1", (6,)), ("timestamp_us", "<u4"),
    ("factory", "u1"), ("sequence", "<u4")])
assert PACKET_DTYPE.itemsize == PACKET_SIZE


def encode_packets(azimuths: npt.ArrayLike, distances_m: npt.ArrayLike,
                   reflectivity: npt.ArrayLike, packet_times_ns: npt.ArrayLike,
                   seq0: int = 0, return_mode: int = 0x37, rpm: int = 600) -> np.ndarray:
    """Encode n packets; returns (n, 1080) uint8 (``bytes(row)`` is one UDP payload).

    ``azimuths`` (n, 8) degrees per block; ``distances_m`` (n, 8, 32), 0 / nan / inf = no
    return; ``reflectivity`` (n, 8, 32) 0..255; ``packet_times_ns`` (n,) UTC ns, whole
    microseconds (finer parts are truncated, as the wire holds microseconds).
    """
    az = np.asarray(azimuths, dtype=np.float64)
    n = az.shape[0]
    dist = np.asarray(distances_m, dtype=np.float64).reshape(n, 8, 32)
    raw = np.where(np.isfinite(dist) & (dist > 0), np.rint(dist / 0.004), 0.0)
    times = np.asarray(packet_times_ns, dtype=np.int64).reshape(n)
    dual = return_mode in (0x39, 0x3B, 0x3C)
    p = np.zeros(n, dtype=PACKET_DTYPE)
    p["sop"] = (0xEE, 0xFF)
    p["protocol"] = (6, 1)
    p["laser_num"], p["block_num"], p["dis_unit"], p["flags"] = 32, 8, 4, 0x01
    p["first_block_return"] = 1 if dual else 0  # 1: the first block holds the last return
    p["return_num"] = 2 if dual else 1
    blocks = p["blocks"]
    blocks["azimuth"] = np.rint(np.mod(az, 360.0) * 100).astype(np.int64) % 36000
    units = blocks["units"]
    units["distance"] = np.clip(raw, 0, 65535).astype(np.uint16)
    units["reflectivity"] = np.clip(np.asarray(reflectivity), 0, 255).astype(np.uint8)
    units["reserved"] = 0xFF  # what a real XT32 sends here (confidence on the XT32M)
    p["return_mode"] = return_mode
    p["motor_speed"] = rpm
    secs = times // 1_000_000_000
    p["timestamp_us"] = (times % 1_000_000_000) // 1000
    dt = secs.astype("datetime64[s]")
    days = dt.astype("datetime64[D]")
    months = dt.astype("datetime64[M]")
    years = dt.astype("datetime64[Y]")
    sod = (dt - days).astype(np.int64)
    p["utc"] = np.stack([years.astype(np.int64) + 70, (months - years).astype(np.int64) + 1,
                         (days - months).astype(np.int64) + 1, sod // 3600, sod // 60 % 60,
                         sod % 60], axis=-1)
    p["factory"] = 0x42
    p["sequence"] = (np.int64(seq0) + np.arange(n)) % (1 << 32)
    return p.view(np.uint8).reshape(n, PACKET_SIZE)


def load_calibration(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Hesai angle CSV (``Channel,Elevation,Azimuth``; BOM and CRLF allowed) -> 32 each."""
    elev, azo = np.full(32, np.nan), np.full(32, np.nan)
    text = Path(path).read_text(encoding="utf-8-sig")
    for line in text.splitlines():
        parts = line.strip().split(",")
        if len(parts) != 3:
            continue
        try:
            ch, e, a = int(parts[0]), float(parts[1]), float(parts[2])
        except ValueError:
            continue  # the header
        if 1 <= ch <= 32:
            elev[ch - 1], azo[ch - 1] = e, a
    if np.isnan(elev).any():
        raise ValueError(f"{path}: calibration must list channels 1..32")
    return elev, azo


MAX_LAG_NS = 250_000_000  # rendering this far behind the clock skips frames

class Xt32SimOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    rpm: Literal[600, 1200] = 600
    rate_hz: Literal[10, 20] | None = Field(None, description="alternative to rpm")
    return_mode: Literal["strongest", "last", "dual"] = "strongest"
    calibration: Path | None = Field(None, description="angle CSV; nominal angles if unset")
    max_range_m: float = Field(200.0, gt=0, le=262.0)
    range_noise_m: float = Field(0.02, ge=0)
    beam_divergence_deg: float | None = Field(
        None, ge=0, le=2, description="FWHM; None: the product's (lidar_physics.PRODUCTS)")
    seq0: int = Field(0, ge=0, lt=1 << 32)
    source_port: int = Field(0, ge=0, le=65535)
    burst_ms: float = Field(5.0, gt=0, le=100, description="packets are sent in bursts this long")
    seed: int | None = None
    gps_target: str | None = Field("127.0.0.1:10110",
                                   description="where the 1 Hz GPS packets go; null: none")
    gps_locked: bool = Field(True, description="the PPS lock flag the GPS packets carry")
    ptc_listen: str | None = Field("127.0.0.1:0", description="PTC (TCP) server address; "
                                                              "port 0 = a free port; null: none")

    @field_validator("gps_target")
    @classmethod
    def _hostport(cls, v: str | None) -> str | None:
        if v is not None:
            parse_hostport(v)
        return v

    @field_validator("ptc_listen")
    @classmethod
    def _listen(cls, v: str | None) -> str | None:
        if v is not None:
            parse_listen(v)
        return v

    @model_validator(mode="after")
    def _rate(self) -> Xt32SimOptions:
        if (self.rate_hz is not None and "rpm" in self.model_fields_set
                and self.rpm != self.rate_hz * 60):
            raise ValueError(f"rate_hz {self.rate_hz} disagrees with rpm {self.rpm}")
        return self

    @property
    def effective_rpm(self) -> int:
        return self.rate_hz * 60 if self.rate_hz is not None else self.rpm


@dataclass(frozen=True)
class Xt32Frame:
    """One revolution: packets plus the ground truth behind them."""

    rev: int
    packets: np.ndarray  # (n, 1080) uint8
    packet_times_ns: np.ndarray  # (n,) T of each packet
    firing_ns: np.ndarray  # (F,) start of every firing
    azimuth_deg: np.ndarray  # (F,) block azimuth of every firing
    range_m: np.ndarray  # (F, 32) primary (last) return, inf = none
    label: np.ndarray  # (F, 32) target index, WATER, SPRAY or NO_HIT for that return
    render_s: float  # wall time spent ray casting and encoding


class HesaiXt32Sim(SimDevice):
    default_target = "127.0.0.1:2368"

    def __init__(self, spec: SimDeviceSpec, world: World, clock: SimClock) -> None:
        super().__init__(spec, world, clock)
        o: Xt32SimOptions = spec.options  # type: ignore[assignment]
        self.opts = o
        if o.calibration is not None:
            self.elevation, self.azimuth_offset = load_calibration(o.calibration)
        else:
            self.elevation, self.azimuth_offset = NOMINAL_ELEVATION.copy(), np.zeros(32)
        self._set_geometry(o.effective_rpm, o.return_mode)
        self.t0 = -(-clock.start_ns // 1000) * 1000  # first firing, on a whole microsecond
        # Revolution rev starts at t_base + (rev - rev_base) * period_ns; its first packet has
        # sequence number seq_base + (rev - rev_base) * packets per revolution. A settings
        # change moves the bases to the revolution it takes effect at.
        self._rev_base, self._t_base, self._seq_base = 0, self.t0, o.seq0
        self.standby = False
        tgt = self.address
        gps = parse_hostport(o.gps_target) if o.gps_target else (tgt[0], 10110)
        calib = (o.calibration.read_bytes() if o.calibration is not None else
                 calibration_csv(list(self.elevation), list(self.azimuth_offset)).encode())
        self.control = Xt32Control(self.rpm, self.return_mode, calib, (tgt[0], tgt[1], gps[1]),
                                   self._status_fields)
        self.ptc: PtcServer | None = None
        self.seed = world.scenario.seed if o.seed is None else o.seed
        self._rmount = spec.mount.rotation()
        self._tmount = spec.mount.translation()
        self._refl = world.reflectivity()
        self._surf = world.surfaces()
        self.product = phys.PRODUCTS["XT32"]
        self._alpha = phys.extinction(world.scenario.visibility_m)
        self.divergence_deg = (self.product.divergence_deg if o.beam_divergence_deg is None
                               else o.beam_divergence_deg)
        self.render_ms: list[float] = []
        self._rays, self._rays_for = np.zeros((0, 32, 3)), 0

    def _set_geometry(self, rpm: int, return_mode: str) -> None:
        self.rpm = rpm
        self.return_mode = return_mode
        self.firings = 2000 if rpm == 600 else 1000
        self.step_cdeg = 36000 // self.firings
        self.period_ns = self.firings * FIRING_NS
        self.mode = RETURN_MODES[return_mode]
        self.fpp = 4 if return_mode == "dual" else 8  # firings per packet

    @property
    def packets_per_rev(self) -> int:
        return self.firings // self.fpp

    def rev_start_ns(self, rev: int) -> int:
        return self._t_base + (rev - self._rev_base) * self.period_ns

    def _apply_settings(self, rev: int) -> None:
        """Settings asked for over PTC take effect from revolution ``rev`` (not rendered yet)."""
        c = self.control
        if (c.rpm, c.return_mode, c.standby) == (self.rpm, self.return_mode, self.standby):
            return
        t_next = self.rev_start_ns(rev)
        # nothing is sent in standby, so the sequence numbers carry on where they stopped
        seq_next = self._seq_base + (0 if self.standby else
                                     (rev - self._rev_base) * self.packets_per_rev)
        self.standby = c.standby
        self._set_geometry(c.rpm, c.return_mode)
        self._rev_base, self._t_base, self._seq_base = rev, t_next, seq_next

    def _status_fields(self) -> tuple[int, int, bool, bool]:
        up = max(0, (self.clock.now_ns() - self.clock.start_ns) // NS)
        return (int(up), 0 if self.standby else self.rpm, self.opts.gps_locked,
                self.opts.gps_target is not None)

    # --- rendering (pure; runs in a worker thread) --------------------------------------------
    def labelled_points(self, frame: Xt32Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground truth for perception tests and training: every return the packets of a
        single-return ``frame`` hold, in the vessel body frame (float32), with the
        reflectivity read back from the packets and the label of what it hit (target index,
        WATER, SPRAY). A spray droplet that won the strongest-return slot is labelled SPRAY.
        """
        units = frame.packets.view(PACKET_DTYPE).reshape(-1)["blocks"]["units"]
        dist = units["distance"].reshape(-1, 32).astype(np.float64) * 0.004
        refl = units["reflectivity"].reshape(-1, 32).astype(np.float32)
        truth = np.where(np.isfinite(frame.range_m), frame.range_m, 0.0)
        label = np.where((np.abs(dist - truth) > 0.05) & (dist > 0), SPRAY,
                         frame.label.astype(np.int64))
        alpha = np.radians(frame.azimuth_deg[:, None] + self.azimuth_offset[None, :])
        omega = np.radians(self.elevation)[None, :]
        d = np.stack(np.broadcast_arrays(np.cos(omega) * np.cos(alpha),
                                         np.cos(omega) * np.sin(alpha), -np.sin(omega)), -1)
        has = dist > 0
        xyz = (d[has] * dist[has][:, None]) @ self._rmount.T + self._tmount
        return xyz.astype(np.float32), refl[has], label[has]

    def _body_rays(self) -> np.ndarray:
        """(firings, 32, 3) unit rays of one revolution in the body frame (cached per spin
        rate: the angles only change with the calibration, which is fixed)."""
        if self._rays_for != self.firings:
            az = (np.arange(self.firings) * self.step_cdeg) % 36000
            alpha = np.radians(az[:, None] / 100.0 + self.azimuth_offset[None, :])
            omega = np.radians(self.elevation)[None, :]
            d_frd = np.stack(np.broadcast_arrays(np.cos(omega) * np.cos(alpha),
                                                 np.cos(omega) * np.sin(alpha),
                                                 -np.sin(omega)), axis=-1)
            self._rays, self._rays_for = d_frd @ self._rmount.T, self.firings
        return self._rays

    def render_frame(self, rev: int) -> Xt32Frame:
        w0 = time.perf_counter()
        F, C = self.firings, 32
        k = np.arange(F)
        fire = self.rev_start_ns(rev) + k * FIRING_NS
        az_c = (k * self.step_cdeg) % 36000
        st = scan_pose.own_states(self.world, fire)
        r_att = scan_pose.attitudes(st)
        origins = st["ned"] + r_att @ self._tmount
        d_ned = scan_pose.rotate(r_att, self._body_rays()).reshape(-1, 3)
        t_ref = int(fire[0])
        dt = (((fire - t_ref)[:, None] + 6000 + 1512 * np.arange(C)[None, :]) / 1e9).ravel()
        scene = self.world.scene(t_ref)
        rng_ = np.random.default_rng((self.seed, rev, 0x32))
        wp = self.world.scenario.water
        echo = water_returns(d_ned[:, 2], wp.return_probability, wp.falloff, rng_)
        o_rays = np.repeat(origins, C, axis=0)
        beams, near = phys.beam_directions(o_rays, d_ned, scene, dt, self.divergence_deg, rng_,
                                           echo)
        hits = cast(o_rays, beams, scene, dt, max_range=self.opts.max_range_m,
                    water_returns=echo, target_rays=near)
        rng, lab = hits.range.copy(), hits.label.copy()
        refl = phys.apply_to_hits(self.product, rng, lab, hits.cos_inc, self._refl, self._surf,
                                  self._alpha, rng_)
        wat = np.flatnonzero(lab == WATER)
        keep = echo[wat]
        lost = wat[~keep]
        rng[lost], lab[lost] = np.inf, -1
        refl[wat[keep]] = rng_.uniform(wp.intensity[0], wp.intensity[1], int(keep.sum()))
        if self.opts.range_noise_m > 0:
            has = np.isfinite(rng)
            rng[has] += rng_.normal(0.0, self.opts.range_noise_m, int(has.sum()))
        s_rng, s_refl = self._spray(o_rays[:, 2], d_ned[:, 2], rng, rng_)
        has_p, has_s = np.isfinite(rng), np.isfinite(s_rng)
        only_s = has_s & ~has_p
        last_r, last_i = np.where(only_s, s_rng, rng), np.where(only_s, s_refl, refl)
        last_lab = np.where(only_s, SPRAY, lab)
        if self.return_mode == "dual":
            both = has_p & has_s
            odd_r, odd_i = np.where(both, s_rng, last_r), np.where(both, s_refl, last_i)
            dist = np.stack([last_r.reshape(F, C), odd_r.reshape(F, C)], axis=1)
            refl_b = np.stack([last_i.reshape(F, C), odd_i.reshape(F, C)], axis=1)
            az_b = np.repeat(az_c / 100.0, 2)
        else:
            if self.return_mode == "strongest":
                s_wins = has_s & (~has_p | (s_refl > refl))
            else:
                s_wins = only_s
            dist = np.where(s_wins, s_rng, rng)
            refl_b = np.where(s_wins, s_refl, refl)
            az_b = az_c / 100.0
        n_pk = F // self.fpp
        dist = np.where(np.asarray(dist) <= self.opts.max_range_m, dist, np.inf)
        times = fire[self.fpp - 1::self.fpp]
        seq0 = (self._seq_base + (rev - self._rev_base) * n_pk) % (1 << 32)
        packets = encode_packets(np.reshape(az_b, (n_pk, 8)), np.reshape(dist, (n_pk, 8, C)),
                                 np.rint(np.reshape(refl_b, (n_pk, 8, C))), times, seq0,
                                 self.mode, self.rpm)
        return Xt32Frame(rev, packets, times, fire, az_c / 100.0, last_r.reshape(F, C),
                         last_lab.reshape(F, C), time.perf_counter() - w0)

    def _spray(self, o_down: np.ndarray, d_down: np.ndarray, surface: np.ndarray,
               rng_: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Weak droplet returns within the spray band over the sea near the sensor, in front
        of whatever each ray hits; (range or inf, reflectivity) per ray."""
        sp = self.world.scenario.spray
        s_rng, s_refl = np.full(surface.shape, np.inf), np.zeros(surface.shape)
        if not sp.points_per_frame:
            return s_rng, s_refl
        cand, r_lo, r_hi = spray_band(o_down, d_down, surface, sp.height_m, sp.radius_m)
        if cand.size == 0:
            return s_rng, s_refl
        j = rng_.choice(cand.size, size=min(sp.points_per_frame, cand.size), replace=False)
        pick = cand[j]
        s_rng[pick] = rng_.uniform(r_lo[j], r_hi[j])
        s_refl[pick] = rng_.uniform(sp.intensity[0], sp.intensity[1], pick.size)
        return s_rng, s_refl

    # --- the device ------------------------------------------------------------------------------
    def _next_rev(self, rev: int) -> int:
        """The revolution to render next: the one after ``rev``, unless rendering has fallen
        ``MAX_LAG_NS`` behind the clock. A real head never lags, so the simulated one skips
        to a revolution it can send on time (counted as ``skipped_late``). Only at real time
        or slower: faster than that (and in the clock's fast mode) every frame is sent."""
        nxt = rev + 1
        if self.clock.fast or self.clock.speed > 1.0:  # faster than real time: a test
            return nxt  # rig wants every frame, late or not
        ahead = int(np.median(self.render_ms) * 1e6) if self.render_ms else 0
        late = self.clock.now_ns() + ahead - self.rev_start_ns(nxt)
        if late > MAX_LAG_NS:  # a passing spike (a settings change) is sent late, whole
            skip = -(-late // self.period_ns)
            self.counters["skipped_late"] += int(skip)
            nxt += int(skip)
        return nxt

    def first_rev(self) -> int:
        return max(0, math.ceil((self.clock.now_ns() - self.t0) / self.period_ns))

    async def run(self) -> None:
        self.clock.join()
        sender = UdpSender(self.address, self.counters, self.opts.source_port)
        await sender.open()
        aux: list[asyncio.Future[None]] = []
        if self.opts.ptc_listen is not None:
            self.ptc = PtcServer(self.control.command, self.counters)
            await self.ptc.start(*parse_listen(self.opts.ptc_listen))
        if self.opts.gps_target is not None:
            aux.append(asyncio.ensure_future(send_gps_packets(
                self.world, self.clock, parse_hostport(self.opts.gps_target),
                lambda: self.opts.gps_locked, self.counters)))
        rev = self.first_rev()
        pending: asyncio.Future[Xt32Frame] | None = asyncio.ensure_future(
            asyncio.to_thread(self.render_frame, rev))
        try:
            while True:
                frame = await pending if pending is not None else None
                if frame is None:  # standby: the head does not send this revolution
                    await self.clock.sleep_until(self.rev_start_ns(rev + 1))
                rev = self._next_rev(rev)
                self._apply_settings(rev)
                pending = None if self.standby else asyncio.ensure_future(
                    asyncio.to_thread(self.render_frame, rev))
                if frame is not None:
                    self.render_ms = (self.render_ms + [frame.render_s * 1e3])[-50:]
                    await self._send(frame, sender)
                    self.counters["frames"] += 1
        finally:
            if pending is not None:
                pending.cancel()
            for task in aux:
                task.cancel()
            for task in aux:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            if self.ptc is not None:
                await self.ptc.close()
            sender.close()

    async def _send(self, frame: Xt32Frame, sender: UdpSender) -> None:
        ready = frame.packet_times_ns + 6000 + 1512 * 31  # the packet's last channel fired
        if self.clock.now_ns() - int(ready[0]) > self.period_ns:
            self.counters["late_frames"] += 1  # rendering does not keep up with this speed
        burst = int(self.opts.burst_ms * 1e6)
        edges = np.searchsorted(ready, np.arange(ready[0], ready[-1] + burst, burst), "right")
        start = 0
        for end in np.unique(edges):
            if end <= start:
                continue
            await self.clock.sleep_until(int(ready[end - 1]))
            sender.send(bytes(row) for row in frame.packets[start:end])
            self.counters["packets"] += int(end - start)
            start = int(end)
        if start < len(ready):
            await self.clock.sleep_until(int(ready[-1]))
            sender.send(bytes(row) for row in frame.packets[start:])
            self.counters["packets"] += len(ready) - start

    def status(self) -> dict[str, object]:
        out: dict[str, object] = dict(super().status())
        out.update(rpm=self.rpm, return_mode=self.return_mode, standby=self.standby)
        if self.ptc is not None and self.ptc.address is not None:
            out["ptc"] = f"{self.ptc.address[0]}:{self.ptc.address[1]}"
        if self.render_ms:
            out["render_ms_mean"] = round(float(np.mean(self.render_ms)), 2)
        return out


def make_hesai_xt32(spec: SimDeviceSpec, world: World, clock: SimClock) -> HesaiXt32Sim:
    return HesaiXt32Sim(spec, world, clock)
