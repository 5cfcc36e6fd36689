"""Ouster OS0/OS1/OS2 driver: UDP lidar (7502) and IMU (7503) packets -> frames and IMU samples.

The live driver and replay share one :class:`OusterDecoder` (pure, synchronous): lidar
datagrams go to the :class:`~drivers.ouster.assembler.FrameAssembler`, IMU datagrams are decoded
(:func:`~drivers.ouster.protocol.decode_imu`: the IMU frame through the metadata's
``imu_to_sensor_transform`` into the sensor's FRD axes, g -> m/s^2, deg/s -> rad/s) and
published as :class:`edge.messages.ImuSample`, stamped on the lidar's time scale (the same
sensor clock verdict) at the mean of the accelerometer and gyro read times (Ouster, "IMU Data
Legacy": both share the lidar clock, and their average serves most uses). The latest is in
``notes["imu"]``, a short history in ``decoder.imu``. Metadata comes from a JSON file or from
the sensor's HTTP API at start-up.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO, ClassVar

from pydantic import ConfigDict, Field, field_validator, model_validator

from drivers.ouster.assembler import FrameAssembler, SensorClock
from drivers.ouster.metadata import (
    MetadataError,
    SensorInfo,
    fetch_metadata,
    load_metadata,
    parse_metadata,
)
from drivers.ouster.protocol import ImuSample, decode_imu, imu_packet_size
from drivers.ouster.replay_guess import guess_replay
from edge.config import SensorSpec
from edge.decode_guard import DecodeGuard
from edge.decode_worker import DecodeWorker
from edge.driver import Driver, Publish
from edge.errors import DeviceOpenError, DriverError
from edge.messages import ImuSample as ImuMessage
from edge.messages import Message, PointCloud, TimeQuality
from edge.pcap import read_udp
from edge.source_filter import PacketSourceOptions, SourceFilter, resolve_source
from edge.stream_time import StreamTimeGate
from edge.udp import (
    DEFAULT_RCVBUF,
    Source,
    kernel_drops,
    open_sourced_receiver,
    parse_hostport,
    validate_hostport,
)

_LOG = logging.getLogger(__name__)
_FLUSH = "\0flush"  # not a stream: asks the decode worker to flush the open frame
LIDAR_PORT = 7502
IMU_PORT = 7503

__all__ = ["FrameAssembler", "OusterDecoder", "OusterDriver", "OusterOptions", "replay_pcap"]


class OusterOptions(PacketSourceOptions):
    """Settings of one Ouster (the keys of its block under ``sensors:``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "lidar"
    guess_replay: ClassVar = staticmethod(guess_replay)  # edge replay finds the sensor itself

    metadata: Path | None = Field(None, description="sensor metadata JSON (flat or nested)")
    sensor_host: str | None = Field(
        None, description="host[:port] of the sensor's HTTP API; metadata is fetched from "
                          "GET /api/v1/sensor/metadata at start-up when no file is given")
    lidar_listen: str = Field("0.0.0.0:7502", description="local address:port for lidar packets")
    imu_listen: str | None = Field("0.0.0.0:7503", description="for IMU packets; null: off")
    rcvbuf_bytes: int = Field(DEFAULT_RCVBUF, ge=65536)
    clock_tolerance_s: float = Field(86400.0, gt=0)
    min_range_m: float = Field(0.0, ge=0)
    max_range_m: float = Field(2000.0, gt=0)
    verify_crc: bool = Field(True, description="check the fw 3.x packet CRC-64")
    ptp_utc_offset_s: float = Field(
        37.0, ge=0, le=100, description="PTP time (TAI) minus UTC, used in TIME_FROM_PTP_1588")
    http_timeout_s: float = Field(5.0, gt=0)

    @field_validator("lidar_listen", "imu_listen")
    @classmethod
    def _listen(cls, value: str | None) -> str | None:
        return value if value is None else validate_hostport(value)

    @model_validator(mode="after")
    def _check(self) -> OusterOptions:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be smaller than max_range_m")
        if self.metadata is None and not self.sensor_host:
            raise ValueError("set metadata (the sensor's JSON file) or sensor_host (to fetch it "
                             "from the sensor's HTTP API)")
        if self.metadata is not None:
            try:
                load_metadata(self.metadata)
            except MetadataError as err:
                raise ValueError(str(err)) from None
        return self


class OusterDecoder:
    """Raw Ouster datagrams -> messages; what the live driver and replay both run."""

    IMU_HISTORY = 512
    IMU_WINDOW_NS = 1_000_000_000
    STAMP_SPREAD_NS = 10_000_000  # accel and gyro read further apart than this: use gyro time

    def __init__(self, sensor: str, info: SensorInfo, options: OusterOptions | None = None, *,
                 counters: Counter[str] | None = None,
                 notes: dict[str, Any] | None = None) -> None:
        o = options if options is not None else OusterOptions.model_construct()
        self.sensor = sensor
        self.info = info
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self.notes: dict[str, Any] = notes if notes is not None else {}
        self.assembler = FrameAssembler(
            sensor, info, counters=self.counters, notes=self.notes, min_range_m=o.min_range_m,
            max_range_m=o.max_range_m, clock_tolerance_s=o.clock_tolerance_s,
            verify_crc=o.verify_crc, ptp_utc_offset_s=o.ptp_utc_offset_s)
        self.clock: SensorClock = self.assembler.clock  # one sensor clock for both streams
        self.imu: deque[ImuSample] = deque(maxlen=self.IMU_HISTORY)
        # IMU packets far from the IMU stream's time (garbage that parses, another sensor)
        # are dropped before they sway the clock verdict the lidar frames share.
        self._imu_gate = StreamTimeGate(sensor, Counter(), self.IMU_WINDOW_NS)
        self._imu_size = imu_packet_size(info.imu_profile, info.imu_measurements_per_packet)
        self._imu_quality = TimeQuality.HOST
        self.notes.setdefault("sensor", info.describe())
        self.notes.setdefault("timestamp_mode", info.timestamp_mode or "unknown")

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        if stream == "lidar":
            return list(self.assembler.feed(payload, rx_ns))
        if stream == "imu":
            return list(self.imu_messages(payload, rx_ns))
        if stream == "metadata":  # recorded at start-up; this decoder already has it
            return []
        self.counters[f"unknown_stream_{stream}"] += 1
        return []

    def feed_imu(self, payload: bytes, rx_ns: int) -> list[ImuSample]:
        """Decode one IMU datagram into samples on the common time scale."""
        c = self.counters
        c["imu_packets"] += 1
        samples = decode_imu(payload, self.info) if len(payload) == self._imu_size else None
        if samples is None:
            c["imu_rejected"] += 1
            return []
        if samples and not self._imu_gate.admit(samples[-1].gyro_ns, rx_ns):
            c["imu_rejected"] += 1
            c["imu_stale_or_foreign"] += 1
            return []
        c["imu_accepted"] += 1
        if not samples:
            return []
        verdict = self.clock.verdict(samples[-1].gyro_ns, rx_ns)
        self._imu_quality = verdict.quality
        out = [ImuSample(s.t_ns + verdict.offset_ns, s.accel_mps2, s.gyro_rps, s.sys_ns,
                         s.accel_ns, s.gyro_ns) for s in samples]
        c["imu_samples"] += len(out)
        self.imu.extend(out)
        last = out[-1]
        self.notes["imu"] = {"t_ns": last.t_ns, "accel_mps2": list(last.accel_mps2),
                             "gyro_rps": list(last.gyro_rps),
                             "time_quality": verdict.quality.name}
        return out

    def imu_messages(self, payload: bytes, rx_ns: int) -> list[ImuMessage]:
        """One IMU datagram as :class:`edge.messages.ImuSample` messages (none when rejected)."""
        samples = self.feed_imu(payload, rx_ns)
        out = []
        for s in samples:
            spread = s.accel_ns - s.gyro_ns
            if abs(spread) > self.STAMP_SPREAD_NS:
                self.counters["imu_stamp_spread"] += 1
                spread = 0
            out.append(ImuMessage(self.sensor, s.t_ns + spread // 2, s.accel_mps2, s.gyro_rps,
                                  self._imu_quality))
        return out

    def flush(self) -> list[Message]:
        """The open frame, if any, as a partial frame."""
        frame = self.assembler.flush()
        return [frame] if frame is not None else []

    @property
    def latest_imu(self) -> ImuSample | None:
        return self.imu[-1] if self.imu else None


class RecordedMetadataDecoder:
    """Replay of a sensor whose metadata came over HTTP: the recording holds it as the
    "metadata" stream (tapped at start-up), and decoding begins once it has been read."""

    def __init__(self, sensor: str, options: OusterOptions) -> None:
        self.sensor = sensor
        self.options = options
        self.counters: Counter[str] = Counter()
        self.inner: OusterDecoder | None = None

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        if stream == "metadata":
            try:
                info = parse_metadata(payload, f"{self.sensor} recording")
            except MetadataError:
                self.counters["metadata_rejected"] += 1
                return []
            self.inner = OusterDecoder(self.sensor, info, self.options, counters=self.counters)
            return []
        if self.inner is None:
            self.counters["before_metadata"] += 1
            return []
        return self.inner.feed(stream, payload, rx_ns)

    def flush(self) -> list[Message]:
        return self.inner.flush() if self.inner is not None else []


class OusterDriver(Driver):
    """Listens for an Ouster's lidar and IMU packets and publishes one PointCloud per frame."""

    streams = ("lidar", "imu")

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        if not isinstance(spec.options, OusterOptions):
            raise TypeError(f"{spec.name}: expected OusterOptions, got {type(spec.options)}")
        self.options: OusterOptions = spec.options
        self.info: SensorInfo | None = None
        if self.options.metadata is not None:
            self.info = load_metadata(self.options.metadata)
            self.notes["metadata"] = str(self.options.metadata)
        self._decoder: OusterDecoder | None = None
        self._metadata_json: bytes | None = None  # what the sensor's HTTP API answered
        self.guard = DecodeGuard(self.name, self.counters,
                                 max_consecutive=self.options.max_decode_exceptions)

    def _sensor_info(self) -> SensorInfo:
        """The metadata: from the file, else fetched once from the sensor (blocking)."""
        if self.info is None:
            host = self.options.sensor_host
            assert host is not None  # the options insist on one of the two
            self.info, self._metadata_json = fetch_metadata(host, self.options.http_timeout_s)
            self.notes["metadata"] = self.info.source
            _LOG.info("%s: metadata from %s: %s", self.name, self.info.source,
                      self.info.describe())
        return self.info

    def make_decoder(self) -> OusterDecoder | RecordedMetadataDecoder:
        """A fresh decoder, of the kind the live path runs, with its own counters.

        Without a metadata file the recording's "metadata" stream supplies it: replay never
        reaches out to a sensor.
        """
        if self.info is None and self.options.metadata is None:
            return RecordedMetadataDecoder(self.name, self.options)
        return OusterDecoder(self.name, self._sensor_info(), self.options)

    async def _source_filter(self, decoder: OusterDecoder) -> SourceFilter:
        """Who the sensor is: ``sensor_address``, else ``sensor_host``'s address (the port
        learned), else learned from the stream."""
        o = self.options
        text = o.sensor_address or (parse_hostport(o.sensor_host, 80)[0] if o.sensor_host
                                    else None)
        host, port = await resolve_source(text) if text else (None, None)
        return SourceFilter(self.name, decoder.assembler.packet_time, self.counters, self.notes,
                            host=host, port=port)

    async def run(self, publish: Publish) -> None:
        opts = self.options
        loop = asyncio.get_running_loop()
        if self.info is None:  # MetadataError (a DriverError): the supervisor retries
            await loop.run_in_executor(None, self._sensor_info)
        info = self._sensor_info()
        if self._metadata_json is not None:  # recorded first, so replay can decode
            self.raw("metadata", self._metadata_json, time.time_ns())
        if self._decoder is None:  # kept across restarts: mismatches are told once
            self._decoder = OusterDecoder(self.name, info, opts, counters=self.counters,
                                          notes=self.notes)
        decoder = self._decoder
        decoder.clock.timebase = self.timebase
        decoder.flush()  # a frame cut by the last failure is not glued to new packets
        failed: asyncio.Future[None] = loop.create_future()
        last_lidar = [time.monotonic()]  # when the last lidar datagram came
        source = await self._source_filter(decoder)
        guard = self.guard
        flush_asked = [False]  # a flush on silence is queued (the worker does it)

        def feed(stream: str, data: bytes, rx_ns: int) -> list[Message] | None:
            if stream == _FLUSH:
                return decoder.flush()
            return guard.call(decoder.feed, stream, data, rx_ns)

        def deliver(message: Message) -> None:
            publish(message)
            self.mark_published()

        # the decoder on a thread of its own (a frame's decode off the event loop); every
        # stream and the flushes through the one worker, so it sees them in arrival order
        worker = DecodeWorker(self.name, feed, deliver, loop, self.counters)

        def receiver(stream: str) -> Callable[[bytes, int, Source], None]:
            def on_datagram(data: bytes, rx_ns: int, src: Source) -> None:
                if stream == "lidar":
                    if not source.admit(data, src, rx_ns):
                        return
                    last_lidar[0] = time.monotonic()
                    flush_asked[0] = False
                    if source.backlog:  # the packets that proved the sensor's address
                        for old, old_rx in source.take_backlog():
                            handle(old, old_rx)
                elif not source.same_host(src):
                    return
                handle(data, rx_ns)

            def handle(data: bytes, rx_ns: int) -> None:
                try:
                    self.raw(stream, data, rx_ns)
                except Exception:  # a recorder's failure must not stop the sensor
                    self.counters["tap_errors"] += 1
                worker.submit(stream, data, rx_ns)
            return on_datagram

        def fail(exc: Exception) -> None:
            if not failed.done():
                failed.set_exception(exc)

        def on_error(exc: Exception) -> None:
            fail(DriverError(f"{self.name}: UDP socket error: {exc}"))

        guard.arm(lambda exc: loop.call_soon_threadsafe(fail, exc))  # from the worker

        transports: list[asyncio.DatagramTransport] = []
        socks: list[tuple[str, Any]] = []
        try:
            for stream, listen, port in (("lidar", opts.lidar_listen, LIDAR_PORT),
                                         ("imu", opts.imu_listen, IMU_PORT)):
                if listen is None:
                    continue
                host, port = parse_hostport(listen, port)
                try:
                    transport, sock, report = await open_sourced_receiver(
                        host, port, receiver(stream), on_error, rcvbuf=opts.rcvbuf_bytes)
                except OSError as err:
                    raise DeviceOpenError(
                        f"{self.name}: cannot listen for {stream} packets on {listen}: {err}"
                    ) from err
                transports.append(transport)
                socks.append((stream, sock))
                self.notes[f"{stream}_listen"] = f"{host}:{sock.getsockname()[1]}"
                self.notes[f"{stream}_rcvbuf_granted"] = report.granted
                self.notes[f"{stream}_rcvbuf_clamped"] = report.clamped
            period = 1.0 / info.fps
            next_drops = 0.0
            while True:
                done, _ = await asyncio.wait({failed}, timeout=max(period / 2, 0.02))
                if done:
                    failed.result()
                if decoder.assembler.open and not flush_asked[0] \
                        and time.monotonic() - last_lidar[0] > 2 * period:
                    self.counters["flushed_on_silence"] += 1  # the sensor went quiet mid-frame
                    flush_asked[0] = True
                    worker.submit(_FLUSH, b"", 0)
                if time.monotonic() >= next_drops:  # /proc/net/udp: once a second is plenty
                    self._read_kernel_drops(socks)
                    next_drops = time.monotonic() + 1.0
        finally:
            self._read_kernel_drops(socks)
            for transport in transports:
                transport.close()
            worker.close()

    def _read_kernel_drops(self, socks: list[tuple[str, Any]]) -> None:
        for stream, sock in socks:
            drops = kernel_drops(sock)
            if drops is not None:
                self.counters[f"{stream}_kernel_drops"] = drops


def replay_pcap(
    source: str | Path | BinaryIO,
    info: SensorInfo | str | Path,
    options: OusterOptions | None = None,
    *,
    sensor: str = "ouster",
    lidar_port: int | None = None,
    imu_port: int | None = None,
    counters: Counter[str] | None = None,
    include_partial: bool = False,
    decoder: OusterDecoder | None = None,
) -> Iterator[PointCloud]:
    """Frames from a capture through the live decoder, with the capture time as receive time.

    Ports default to the metadata's ``udp_port_lidar``/``udp_port_imu`` (7502/7503 when absent).
    """
    if not isinstance(info, SensorInfo):
        info = load_metadata(info)
    lidar_port = lidar_port or info.udp_port_lidar or LIDAR_PORT
    imu_port = imu_port or info.udp_port_imu or IMU_PORT
    if decoder is None:
        decoder = OusterDecoder(sensor, info, options, counters=counters)
    for pkt in read_udp(source):
        stream = ("lidar" if pkt.dst_port == lidar_port else
                  "imu" if pkt.dst_port == imu_port else None)
        if stream is None:
            continue
        for message in decoder.feed(stream, pkt.payload, pkt.t_ns):
            if isinstance(message, PointCloud):
                yield message
    if include_partial:
        for message in decoder.flush():
            if isinstance(message, PointCloud):
                yield message
