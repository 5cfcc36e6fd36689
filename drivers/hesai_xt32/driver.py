"""Hesai Pandar XT32 driver: UDP point-cloud and GPS packets -> one PointCloud per rotation.

Decoding lives in :mod:`drivers.hesai_xt32.assembler` (``Xt32Decoder``), shared by this live
driver, :func:`replay_pcap` and ``edge replay``; every datagram goes through ``Driver.raw``
first so a recorder can tap it. The decoder runs on a thread of its own
(:class:`edge.decode_worker.DecodeWorker`): a rotation's decode takes several milliseconds
(tens on a loaded core), which on the event loop delayed every sink burst and every other
sensor's packets behind it; the datagram callback now only taps and queues the packet, and
the rotation is published back on the loop.

With ``ptc_host`` set the driver reads the sensor's own calibration (unless a file is
configured), configuration and status over PTC (TCP 9347) at start; any failure there is
logged and the configured or nominal calibration is used. The GPS port is auxiliary: when it
cannot be bound the point cloud still flows and the bind is retried.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO, ClassVar, Literal

from pydantic import ConfigDict, Field, field_validator, model_validator

from drivers.hesai_xt32.assembler import FrameAssembler, FrameStats, Xt32Decoder
from drivers.hesai_xt32.calibration import CalibrationError, Xt32Calibration, parse_angles
from drivers.hesai_xt32.gps import DEFAULT_GPS_PORT
from drivers.hesai_xt32.protocol import DEFAULT_MAX_RANGE_M, DEFAULT_MIN_RANGE_M, inspect_packet
from drivers.hesai_xt32.ptc import PTC_PORT, RETURN_MODE_CODES, read_sensor_info, return_mode_name
from drivers.hesai_xt32.replay_guess import guess_replay
from edge.config import SensorSpec
from edge.decode_guard import DecodeGuard
from edge.decode_worker import DecodeWorker
from edge.driver import Driver, Publish
from edge.errors import DeviceOpenError, DriverError
from edge.messages import PointCloud
from edge.pcap import read_udp
from edge.source_filter import PacketSourceOptions, SourceFilter, resolve_source
from edge.udp import (
    DEFAULT_RCVBUF,
    Source,
    kernel_drops,
    open_sourced_receiver,
    parse_hostport,
    validate_hostport,
)

__all__ = ["FrameAssembler", "FrameStats", "Xt32Decoder", "Xt32Driver", "Xt32Options",
           "replay_pcap"]
_LOG = logging.getLogger(__name__)
DEFAULT_PORT = 2368


class Xt32Options(PacketSourceOptions):
    """Settings of one XT32 (the keys of its block under ``sensors:``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "lidar"
    guess_replay: ClassVar = staticmethod(guess_replay)  # edge replay finds the sensor itself

    listen: str = Field("0.0.0.0:2368", description="local address:port the sensor sends to")
    calibration: Path | None = Field(None, description="angle-correction CSV; nominal if unset")
    firetimes: Path | None = Field(None, description="firetime CSV; nominal if unset")
    firetime_correction: bool = False
    min_range_m: float = Field(DEFAULT_MIN_RANGE_M, ge=0)
    max_range_m: float = Field(DEFAULT_MAX_RANGE_M, gt=0, le=300)
    dual_return_distance_threshold_m: float = Field(0.0, ge=0)
    rcvbuf_bytes: int = Field(DEFAULT_RCVBUF, ge=65536)
    clock_tolerance_s: float = Field(86400.0, gt=0)
    cut_azimuth_deg: float = Field(0.0, ge=0, lt=360)
    gps_listen: str | None = Field("0.0.0.0:10110",
                                   description="local address:port of the GPS/PPS packets; "
                                               "null disables")
    ptc_host: str | None = Field(None, description="sensor address: read calibration, config "
                                                   "and status over PTC (TCP) at start")
    ptc_port: int = Field(PTC_PORT, ge=1, le=65535)
    ptc_timeout_s: float = Field(3.0, gt=0, le=60)
    rpm: Literal[600, 1200] | None = Field(None, description="expected spin rate; a sensor "
                                                             "that differs is reported")
    return_mode: str | None = Field(None, description="expected return mode (strongest, last, "
                                                      "dual, ...); a sensor that differs is "
                                                      "reported")

    @field_validator("listen")
    @classmethod
    def _listen(cls, value: str) -> str:
        return validate_hostport(value)

    @field_validator("gps_listen")
    @classmethod
    def _gps_listen(cls, value: str | None) -> str | None:
        return None if value is None else validate_hostport(value)

    @field_validator("return_mode")
    @classmethod
    def _return_mode(cls, value: str | None) -> str | None:
        return None if value is None else return_mode_name(value)

    @model_validator(mode="after")
    def _check(self) -> Xt32Options:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be smaller than max_range_m")
        if self.calibration is not None or self.firetimes is not None:
            try:
                Xt32Calibration.load(self.calibration, self.firetimes)
            except CalibrationError as err:
                raise ValueError(str(err)) from None
        return self


def replay_pcap(
    source: str | Path | BinaryIO,
    options: Xt32Options | None = None,
    *,
    sensor: str = "hesai_xt32",
    port: int | None = None,
    calibration: Xt32Calibration | None = None,
    counters: Counter[str] | None = None,
    include_partial: bool = False,
) -> Iterator[PointCloud]:
    """Frames from a capture: the datagrams to ``port`` (default: the listen port, 2368) and
    to the GPS port go through the same decoder as live traffic, with the capture time as
    receive time."""
    options = options or Xt32Options()
    if port is None:
        port = parse_hostport(options.listen, DEFAULT_PORT)[1]
    gps_port = (parse_hostport(options.gps_listen, DEFAULT_GPS_PORT)[1]
                if options.gps_listen is not None else None)
    calib = calibration or Xt32Calibration.load(options.calibration, options.firetimes)
    decoder = Xt32Decoder(sensor, options, calib, counters)
    for pkt in read_udp(source):
        stream = "points" if pkt.dst_port == port else "gps" if pkt.dst_port == gps_port else ""
        if stream:
            for msg in decoder.feed(stream, pkt.payload, pkt.t_ns):
                assert isinstance(msg, PointCloud)
                yield msg
    if include_partial:
        yield from decoder.flush()


class Xt32Driver(Driver):
    """Listens for XT32 point-cloud and GPS packets; publishes one PointCloud per rotation."""

    streams = ("points", "gps")

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        if not isinstance(spec.options, Xt32Options):
            raise TypeError(f"{spec.name}: expected Xt32Options, got {type(spec.options)}")
        self.options: Xt32Options = spec.options
        self.calibration = Xt32Calibration.load(self.options.calibration, self.options.firetimes)
        self.notes["calibration"] = self.calibration.source
        self._decoder: Xt32Decoder | None = None
        self._ptc_rpm: int | None = None
        self.guard = DecodeGuard(self.name, self.counters,
                                 max_consecutive=self.options.max_decode_exceptions)

    @property
    def expected_period_s(self) -> float:
        """Seconds per rotation (60 / rpm): a sensor silent this long has stopped sending."""
        if self._decoder is not None and self._decoder.rpm is not None:
            return self._decoder.period_s
        return 60.0 / (self._ptc_rpm or self.options.rpm or 600)

    def make_decoder(self) -> Xt32Decoder:
        """A fresh decoder (own counters and notes) with this sensor's calibration."""
        return Xt32Decoder(self.name, self.options, self.calibration)

    async def _read_ptc(self, host: str, decoder: Xt32Decoder) -> None:
        """Calibration (when no file is configured), config and status over PTC; runs beside
        the receivers so that a sensor whose PTC port is down still delivers points."""
        o = self.options
        info = await read_sensor_info(host, o.ptc_port, o.ptc_timeout_s,
                                      calibration=o.calibration is None)
        if info.calibration_csv is not None:
            source = f"ptc://{host}:{o.ptc_port}"
            try:
                el, az = parse_angles(info.calibration_csv, source)
                self.calibration = Xt32Calibration(el, az, self.calibration.firetime_us, source)
                decoder.assembler.calibration = self.calibration
                self._tap_calibration(info.calibration_csv.encode("utf-8"))
            except CalibrationError as err:
                info.errors["calibration"] = str(err)
        for what, problem in info.errors.items():
            _LOG.warning("%s: PTC %s failed (%s); using %s calibration", self.name, what,
                         problem, self.calibration.source)
        self.notes["calibration"] = self.calibration.source
        if info.errors:
            self.notes["ptc_errors"] = dict(info.errors)
        if info.config is not None:
            cfg = info.config
            self.notes["ptc_config"] = dataclasses.asdict(cfg)
            self._ptc_rpm = cfg.spin_rate if cfg.spin_rate in (600, 1200) else None
            if cfg.return_mode in RETURN_MODE_CODES:
                decoder.check_sensor_config(cfg.return_mode, cfg.spin_rate)
        if info.status is not None:
            self.notes["ptc_status"] = dataclasses.asdict(info.status)

    def _tap_calibration(self, csv: bytes) -> None:
        """Hand the PTC calibration to a recorder too, so a replay decodes with it (stream
        "calibration", which the decoder understands; not listed in ``streams``)."""
        try:
            self.raw("calibration", csv, time.time_ns())
        except Exception:  # a recorder's failure must not stop the sensor
            self.counters["tap_errors"] += 1

    async def _ptc_task(self, host: str, decoder: Xt32Decoder) -> None:
        try:
            await self._read_ptc(host, decoder)
        except Exception:  # PTC is auxiliary: a bug here must not stop the point cloud
            self.counters["internal_errors"] += 1
            _LOG.exception("%s: reading the sensor over PTC failed", self.name)

    async def _source_filter(self) -> SourceFilter:
        """Who the sensor is: ``sensor_address``, else ``ptc_host``'s address (the port
        learned), else learned from the stream."""
        text = self.options.sensor_address or self.options.ptc_host
        host, port = await resolve_source(text) if text else (None, None)

        def key(payload: bytes) -> int | None:  # the packet's time, for learning the source
            check = inspect_packet(payload)
            return check[4] if check[0] is None else None

        return SourceFilter(self.name, key, self.counters, self.notes, host=host, port=port)

    async def run(self, publish: Publish) -> None:
        opts = self.options
        decoder = Xt32Decoder(self.name, opts, self.calibration, self.counters, self.notes)
        decoder.assembler.timebase = self.timebase
        self._decoder = decoder
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[None] = loop.create_future()
        source = await self._source_filter()
        guard = self.guard

        def deliver(msg: PointCloud) -> None:
            publish(msg)
            self.mark_published()

        # every stream through one worker: the decoder sees the packets in arrival order
        worker = DecodeWorker(self.name, lambda stream, data, rx: guard.call(
            decoder.feed, stream, data, rx), deliver, loop, self.counters)

        def receiver(stream: str) -> Callable[[bytes, int, Source], None]:
            def on_datagram(data: bytes, host_rx_ns: int, src: Source) -> None:
                if not (source.admit(data, src, host_rx_ns) if stream == "points"
                        else source.same_host(src)):
                    return
                if source.backlog:  # the packets that proved the sensor's address
                    for old, old_rx in source.take_backlog():
                        handle(old, old_rx)
                handle(data, host_rx_ns)

            def handle(data: bytes, host_rx_ns: int) -> None:
                try:
                    self.raw(stream, data, host_rx_ns)
                except Exception:  # a recorder's failure must not stop the sensor
                    self.counters["tap_errors"] += 1
                worker.submit(stream, data, host_rx_ns)
            return on_datagram

        def fail(exc: Exception) -> None:
            if not failed.done():
                failed.set_exception(exc)

        def on_error(exc: Exception) -> None:
            fail(DriverError(f"{self.name}: UDP socket error: {exc}"))

        guard.arm(lambda exc: loop.call_soon_threadsafe(fail, exc))  # from the worker

        def on_gps_error(exc: Exception) -> None:
            self.counters["gps_socket_errors"] += 1

        host, port = parse_hostport(opts.listen, DEFAULT_PORT)
        try:
            transport, sock, report = await open_sourced_receiver(
                host, port, receiver("points"), on_error, rcvbuf=opts.rcvbuf_bytes)
        except OSError as err:
            worker.close()
            raise DeviceOpenError(f"{self.name}: cannot listen on {opts.listen}: {err}") from err
        self.notes.update(listen=f"{host}:{sock.getsockname()[1]}",
                          rcvbuf_requested=report.requested, rcvbuf_granted=report.granted,
                          rcvbuf_clamped=report.clamped)
        gps_transport: asyncio.DatagramTransport | None = None
        gps_retry = 0.0
        ptc = (asyncio.ensure_future(self._ptc_task(opts.ptc_host, decoder))
               if opts.ptc_host else None)

        async def open_gps() -> asyncio.DatagramTransport | None:
            assert opts.gps_listen is not None
            ghost, gport = parse_hostport(opts.gps_listen, DEFAULT_GPS_PORT)
            try:
                t, gsock, _ = await open_sourced_receiver(ghost, gport, receiver("gps"),
                                                          on_gps_error, rcvbuf=1 << 20)
            except OSError as err:
                if "gps_listen_error" not in self.notes:
                    _LOG.warning("%s: cannot listen for GPS packets on %s (%s); retrying "
                                 "every 10 s", self.name, opts.gps_listen, err)
                self.notes["gps_listen_error"] = str(err)
                return None
            self.notes.pop("gps_listen_error", None)
            self.notes["gps_listen"] = f"{ghost}:{gsock.getsockname()[1]}"
            return t

        try:
            while True:
                if opts.gps_listen is not None and gps_transport is None \
                        and time.monotonic() >= gps_retry:
                    gps_transport = await open_gps()
                    gps_retry = time.monotonic() + 10.0
                drops = kernel_drops(sock)
                if drops is not None:
                    self.counters["kernel_drops"] = drops
                done, _ = await asyncio.wait({failed}, timeout=1.0)
                if done:
                    failed.result()
        finally:
            transport.close()
            if gps_transport is not None:
                gps_transport.close()
            if ptc is not None:
                ptc.cancel()
            worker.close()
