"""MAVLink 2 to an autopilot's proximity avoidance (sink "mavlink").

At ``rate_hz`` (10) on a steady grid, whatever the tick rate, it sends one OBSTACLE_DISTANCE
(the whole 360 deg: the LiDAR's sectors and the tracks, acquiring or tracking, both moved
to the send instant; :mod:`edge.outputs.mavlink`) and one OBSTACLE_DISTANCE_3D per track,
and at ``heartbeat_hz`` (1) a HEARTBEAT as an onboard component (system 1, component 196,
MAV_COMP_ID_OBSTACLE_AVOIDANCE, by default), over UDP (``target``) or a serial ``port``.

A report older than ``stale_after_s`` is not sent as current: nothing goes out (counted),
and ArduPilot, hearing nothing for 500 ms, marks the sensor NoData, which is the truth. The
heartbeat carries on (MAV_STATE_STANDBY while nothing fresh is sent).

A UDP link that fails (ENETUNREACH, an ECONNREFUSED when nothing listens: the socket is
connected, so the kernel says so) is counted, logged once per kind, and ridden out. A serial
port that fails (unplugged) raises, and the supervisor reopens it with backoff; writes run
in a worker thread so a slow port never holds the event loop. What comes back (a ground
station's or the autopilot's HEARTBEAT) is read without blocking and counted.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import socket
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Literal

import serial
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from edge.channel import Latest
from edge.config import SinkSpec
from edge.hookspecs import hookimpl
from edge.messages import TargetReport
from edge.outputs.mavlink import MAX_RANGE_M, SENSOR_TYPES, Encoder, blind_mask, picture
from edge.serial_port import fail_once, serial_reader
from edge.sink import Sink
from edge.udp import parse_hostport

_LOG = logging.getLogger(__name__)
DEFAULT_TARGET = "127.0.0.1:14550"  # a ground station's default UDP port

Write = Callable[[Sequence[bytes]], Awaitable[None]]


class MavlinkSinkOptions(BaseModel):
    """UDP ``target`` (host:port; the default when no ``port`` is given) or a serial
    ``port`` at ``baud``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target: str | None = Field(None, description="UDP host:port (default 127.0.0.1:14550)")
    port: str | None = Field(None, description="serial device, e.g. /dev/ttyAMA0")
    baud: int = Field(115200, gt=0)
    rate_hz: float = Field(10.0, gt=0, le=50, description="OBSTACLE_DISTANCE(_3D) bursts")
    heartbeat_hz: float = Field(1.0, gt=0, le=10)
    system_id: int = Field(1, ge=1, le=255, description="the vehicle's (SYSID_THISMAV)")
    component_id: int = Field(196, ge=1, le=255,
                              description="196: MAV_COMP_ID_OBSTACLE_AVOIDANCE")
    sensor_type: Literal["laser", "ultrasound", "infrared", "radar", "unknown"] = "laser"
    min_distance_m: float = Field(0.5, gt=0)
    max_distance_m: float = Field(200.0, gt=0, le=MAX_RANGE_M,
                                  description="'no obstacle' claims nothing out to here")
    stale_after_s: float = Field(1.0, gt=0, description="reports older than this are not sent")
    max_obstacles_3d: int = Field(20, ge=0, description="OBSTACLE_DISTANCE_3D a burst, "
                                                        "nearest first (0: none)")
    blind_arcs_deg: list[tuple[float, float]] = Field(
        default_factory=list, description="[from, to] clockwise from the bow: sectors the "
                                          "sensors cannot see, sent as unknown (65535)")

    @model_validator(mode="before")
    @classmethod
    def _default_target(cls, data: Any) -> Any:
        if isinstance(data, dict) and not data.get("target") and not data.get("port"):
            return {**data, "target": DEFAULT_TARGET}
        return data

    @field_validator("target")
    @classmethod
    def _hostport(cls, v: str | None) -> str | None:
        if v is not None:
            parse_hostport(v)
        return v

    @model_validator(mode="after")
    def _consistent(self) -> MavlinkSinkOptions:
        if self.port is not None and self.target is not None:
            raise ValueError("set either a UDP 'target' or a serial 'port', not both")
        if self.min_distance_m >= self.max_distance_m:
            raise ValueError(f"min_distance_m ({self.min_distance_m}) must be below "
                             f"max_distance_m ({self.max_distance_m})")
        return self


def _next(due: float, period: float, now: float) -> float:
    """The next due time on a steady grid; after a stall, one period from now (no catch-up)."""
    due += period
    return due if due > now else now + period


def _kind(err: OSError) -> str:
    return errno.errorcode.get(err.errno, str(err.errno)) if err.errno else type(err).__name__


class MavlinkSink(Sink):
    """Sends the obstacle picture to an autopilot (or a ground station) over MAVLink 2."""

    reads_sectors = True  # OBSTACLE_DISTANCE holds the LiDAR's sectors

    def __init__(self, spec: SinkSpec) -> None:
        super().__init__(spec)
        opts = spec.options
        assert isinstance(opts, MavlinkSinkOptions)
        self.options = opts
        self.encoder = Encoder(opts.system_id, opts.component_id, SENSOR_TYPES[opts.sensor_type],
                               opts.min_distance_m, opts.max_distance_m)
        self._blind = blind_mask(opts.blind_arcs_deg) if opts.blind_arcs_deg else None
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._boot_ns = time.monotonic_ns()
        self._logged: set[str] = set()
        self.fresh = False  # the latest burst went out as current

    # -- what goes out --------------------------------------------------------------------

    def burst(self, report: TargetReport | None) -> list[bytes]:
        """One burst's frames for ``report`` at the send instant (``utc_now``); none when
        there is no report or it is stale."""
        now = self.utc_now()
        if report is None:
            self.counters["no_report"] += 1
            self.fresh = False
            return []
        age_s = (now - report.t_ns) * 1e-9
        if abs(age_s) > self.options.stale_after_s:
            self.counters["stale"] += 1
            if self.fresh or "stale" not in self._logged:
                level = logging.WARNING if "stale" not in self._logged else logging.INFO
                self._logged.add("stale")
                _LOG.log(level, "%s: the latest report is %.2f s old; sending no obstacles "
                         "until a fresh one (counted as stale)", self.spec.name, age_s)
            self.fresh = False
            return []
        pic = picture(report, now, self._blind)
        boot_ms = (time.monotonic_ns() - self._boot_ns) // 1_000_000
        frames = [self.encoder.obstacle_distance(pic),
                  *self.encoder.obstacles_3d(pic, boot_ms, self.options.max_obstacles_3d)]
        self.counters["bursts"] += 1
        self.counters["obstacle_distance"] += 1
        self.counters["obstacle_distance_3d"] += len(frames) - 1
        self.fresh = True
        return frames

    def heartbeat(self) -> bytes:
        self.counters["heartbeats"] += 1
        return self.encoder.heartbeat(mavlink.MAV_STATE_ACTIVE if self.fresh
                                      else mavlink.MAV_STATE_STANDBY)

    # -- what comes back ------------------------------------------------------------------

    def received(self, data: bytes) -> None:
        """Count the frames a peer sent (its heartbeats, anything else, bad bytes)."""
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - nothing a peer sends may stop the sink
            self.counters["rx_errors"] += 1
            return
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.counters["rx_bad"] += 1
                continue
            self.counters["rx_frames"] += 1
            if kind == "HEARTBEAT":
                self.counters["rx_heartbeats"] += 1

    def _link_error(self, err: OSError, where: str) -> None:
        self.counters["link_errors"] += 1
        kind = _kind(err)
        if kind not in self._logged:
            self._logged.add(kind)
            _LOG.warning("%s: %s %s failed (%s); counted, carrying on", self.spec.name,
                         where, self.options.target or self.options.port, err)

    # -- the loop -------------------------------------------------------------------------

    async def run(self, reports: Latest[TargetReport]) -> None:
        if self.options.port is not None:
            await self._run_serial(reports, self.options.port)
        else:
            await self._run_udp(reports)

    async def _send_loop(self, reports: Latest[TargetReport], write: Write,
                         failed: asyncio.Future[None] | None = None) -> None:
        loop = asyncio.get_running_loop()
        obs_period = 1.0 / self.options.rate_hz
        hb_period = 1.0 / self.options.heartbeat_hz
        report: TargetReport | None = None
        next_obs = next_hb = loop.time()
        while True:
            if failed is not None and failed.done():
                failed.result()
            now = loop.time()
            due = min(next_obs, next_hb)
            if now < due:
                with contextlib.suppress(asyncio.TimeoutError):
                    report = await asyncio.wait_for(reports.get(), due - now)
                continue
            frames: list[bytes] = []
            if now >= next_obs:
                frames += self.burst(report)
                next_obs = _next(next_obs, obs_period, now)
            if now >= next_hb:
                frames.append(self.heartbeat())
                next_hb = _next(next_hb, hb_period, now)
            if frames:
                await write(frames)

    async def _run_udp(self, reports: Latest[TargetReport]) -> None:
        assert self.options.target is not None
        host, port = parse_hostport(self.options.target)
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        if family == socket.AF_INET and str(addr[0]).endswith(".255"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        connected = False

        def connect() -> bool:
            # connected: the kernel reports an unreachable peer (ECONNREFUSED), and only
            # the peer's datagrams come back
            nonlocal connected
            try:
                sock.connect(addr)
                connected = True
            except OSError as err:
                self._link_error(err, "connecting to")
            return connected

        def readable() -> None:
            while True:
                try:
                    data = sock.recv(65535)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError as err:  # the ICMP of an earlier datagram
                    self._link_error(err, "sending to")
                    return
                self.received(data)

        async def write(frames: Sequence[bytes]) -> None:
            if not connected and not connect():
                return
            for frame in frames:
                try:
                    sock.send(frame)
                    self.counters["sent"] += 1
                except BlockingIOError:
                    self.counters["send_dropped"] += 1  # the socket's buffer is full
                except OSError as err:
                    self._link_error(err, "sending to")

        connect()
        loop.add_reader(sock.fileno(), readable)
        try:
            await self._send_loop(reports, write)
        finally:
            loop.remove_reader(sock.fileno())
            sock.close()

    async def _run_serial(self, reports: Latest[TargetReport], port: str) -> None:
        failed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        fail = fail_once(failed)

        def read_failed(err: Exception) -> None:  # the port went away under the reader
            self._link_error(OSError(str(err)), "reading from")
            fail(err)

        with serial_reader(self.spec.name, port, self.options.baud,
                           lambda data, _t: self.received(data), read_failed,
                           write_timeout=0.5) as ser:

            async def write(frames: Sequence[bytes]) -> None:
                try:  # a worker thread: a port that blocks for a moment holds no one up
                    await asyncio.to_thread(ser.write, b"".join(frames))
                    self.counters["sent"] += len(frames)
                except serial.SerialTimeoutException:
                    self.counters["write_timeouts"] += 1  # the port is slower than the rate
                except OSError as err:  # pyserial's SerialException is one
                    self._link_error(err, "writing to")
                    raise

            await self._send_loop(reports, write, failed)


@hookimpl
def edge_register_sinks(catalog: Any) -> None:
    catalog.add("mavlink", MavlinkSink, options=MavlinkSinkOptions,
                summary="MAVLink 2 OBSTACLE_DISTANCE (72 x 5 deg) and OBSTACLE_DISTANCE_3D "
                        "for ArduPilot's proximity avoidance, HEARTBEAT; UDP or serial")
