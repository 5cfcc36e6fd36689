"""Hesai Pandar XT32 driver: UDP packets -> one PointCloud per rotation.

The :class:`FrameAssembler` checks each packet cheaply, keeps the raw payloads of the open
rotation and, when the azimuth crosses the cut angle, decodes the whole rotation in one
vectorised call (``protocol.decode_packets``). It is pure and synchronous, so the UDP driver
and the pcap replay share it. A rotation's decode takes a few milliseconds, so it runs on the
event loop; the 8 MiB socket buffer holds far more than the packets that arrive meanwhile.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from drivers.hesai_xt32.calibration import CalibrationError, Xt32Calibration
from drivers.hesai_xt32.protocol import (
    DEFAULT_MAX_RANGE_M,
    DEFAULT_MIN_RANGE_M,
    FULL_TURN,
    decode_packets,
    inspect_packet,
)
from edge.config import SensorSpec
from edge.driver import Driver, Publish
from edge.errors import DeviceOpenError, DriverError
from edge.messages import Frame, PointCloud, TimeQuality
from edge.pcap import read_udp
from edge.timebase import judge_sensor_clock
from edge.udp import DEFAULT_RCVBUF, kernel_drops, open_receiver, parse_hostport, validate_hostport

_LOG = logging.getLogger(__name__)
DEFAULT_PORT = 2368


class Xt32Options(BaseModel):
    """Settings of one XT32 (the keys of its block under ``sensors:``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "lidar"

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

    @field_validator("listen")
    @classmethod
    def _listen(cls, value: str) -> str:
        return validate_hostport(value)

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


class FrameAssembler:
    """Packets in, one PointCloud per rotation out; malformed packets are counted, not raised.

    A rotation ends at the packet whose block azimuth crosses ``cut_azimuth_deg``. That
    packet is decoded with the rotation it closes and again with the one it opens: each
    point goes to the rotation its corrected azimuth falls in, as in nebula.
    """

    def __init__(
        self,
        sensor: str,
        calibration: Xt32Calibration,
        options: Xt32Options | None = None,
        *,
        counters: Counter[str] | None = None,
        max_packets: int = 4000,
    ) -> None:
        o = options if options is not None else Xt32Options()
        self.sensor = sensor
        self.calibration = calibration
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self._decode_args = dict(
            min_range_m=o.min_range_m, max_range_m=o.max_range_m,
            dual_return_distance_threshold_m=o.dual_return_distance_threshold_m,
            firetime_correction=o.firetime_correction, cut_azimuth_deg=o.cut_azimuth_deg)
        self._cut = int(round(o.cut_azimuth_deg * 100)) % FULL_TURN
        self._tolerance_s = o.clock_tolerance_s
        self._max_packets = max_packets
        self._payloads: list[bytes] = []
        self._last_rx_ns = 0
        self._start_prev_az: int | None = None  # block azimuth before the buffer's first packet
        self._from_crossing = False  # the buffer starts at a cut crossing (a whole rotation)
        self._complete = True
        self._last_az: int | None = None
        self._last_seq: int | None = None
        self._frame_id = 0
        self._host_clock_logged = False

    @classmethod
    def from_options(cls, sensor: str, options: Xt32Options,
                     calibration: Xt32Calibration | None = None,
                     counters: Counter[str] | None = None) -> FrameAssembler:
        """An assembler with the calibration the options name (nominal when none)."""
        calib = calibration or Xt32Calibration.load(options.calibration, options.firetimes)
        return cls(sensor, calib, options, counters=counters)

    def feed(self, payload: bytes, host_rx_ns: int) -> PointCloud | None:
        """Take one UDP payload; return the rotation it completes, if any."""
        counters = self.counters
        counters["packets"] += 1
        reason, _, last_az, seq = inspect_packet(payload)
        if reason is not None:
            counters[f"rejected_{reason}"] += 1
            return None
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFFFFFFFF
            if gap == 0xFFFFFFFF:  # the same sequence number again
                counters["duplicates"] += 1
                return None
            if gap:
                counters["sequence_gaps"] += 1
                if gap < 0x80000000:
                    counters["packets_lost"] += gap
                self._complete = False
        self._last_seq = seq

        # The head turns < 3 deg per packet, so a drop of more than half a turn from the last
        # block before this packet to its last block means the cut was crossed here.
        prev_az = self._last_az
        crossed = (prev_az is not None and (last_az - self._cut) % FULL_TURN
                   < (prev_az - self._cut) % FULL_TURN - FULL_TURN // 2)
        self._last_az = last_az
        if not self._payloads:
            self._start_prev_az = prev_az
        self._payloads.append(payload)
        self._last_rx_ns = host_rx_ns

        if crossed:
            frame = self._emit(complete=self._complete and self._from_crossing)
            self._payloads = [payload]
            self._start_prev_az = prev_az
            self._from_crossing = True
            self._complete = True
            return frame
        if len(self._payloads) >= self._max_packets:
            counters["rotation_overflows"] += 1
            return self.flush()
        return None

    def flush(self) -> PointCloud | None:
        """The open rotation so far, as an incomplete frame (None when nothing is buffered)."""
        if not self._payloads:
            return None
        frame = self._emit(complete=False, only_turn=-1)
        self._payloads = []
        self._from_crossing = False
        self._complete = True
        return frame

    def _emit(self, complete: bool, only_turn: int | None = -2) -> PointCloud:
        pts = decode_packets(b"".join(self._payloads), self.calibration,
                             prev_azimuth=self._start_prev_az, only_turn=only_turn,
                             **self._decode_args)  # type: ignore[arg-type]
        times = pts.packet_time_ns
        sensor_ns = int(times[-1]) if len(times) else self._last_rx_ns
        verdict = judge_sensor_clock(sensor_ns, self._last_rx_ns, self._tolerance_s)
        t_ns = pts.t_ns
        if verdict.quality == TimeQuality.HOST:
            t_ns += verdict.offset_ns
            self.counters["clock_host_frames"] += 1
            if not self._host_clock_logged:
                _LOG.warning("%s: sensor clock %.0f s from host time; using host receive time",
                             self.sensor, (sensor_ns - self._last_rx_ns) / 1e9)
                self._host_clock_logged = True
        stamp = int(t_ns.min()) if len(t_ns) else sensor_ns + verdict.offset_ns
        frame_id = self._frame_id
        self._frame_id += 1
        self.counters["frames"] += 1
        if not complete:
            self.counters["frames_incomplete"] += 1
        return PointCloud(
            sensor=self.sensor, stamp_ns=stamp, xyz=pts.xyz, t_ns=t_ns,
            intensity=pts.reflectivity.astype(np.float32), channel=pts.channel,
            return_id=pts.return_id, frame=Frame.SENSOR, time_quality=verdict.quality,
            frame_id=frame_id, complete=complete)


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
    """Frames from a capture: the datagrams to ``port`` (default: the listen port, 2368)
    go through the same assembler as live traffic, with the capture time as receive time."""
    options = options or Xt32Options()
    if port is None:
        port = parse_hostport(options.listen, DEFAULT_PORT)[1]
    assembler = FrameAssembler.from_options(sensor, options, calibration, counters)
    for pkt in read_udp(source, dst_port=port):
        frame = assembler.feed(pkt.payload, pkt.t_ns)
        if frame is not None:
            yield frame
    if include_partial:
        last = assembler.flush()
        if last is not None:
            yield last


class Xt32Driver(Driver):
    """Listens for XT32 point-cloud packets and publishes one PointCloud per rotation."""

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        if not isinstance(spec.options, Xt32Options):
            raise TypeError(f"{spec.name}: expected Xt32Options, got {type(spec.options)}")
        self.options: Xt32Options = spec.options
        self.calibration = Xt32Calibration.load(self.options.calibration, self.options.firetimes)
        self.notes["calibration"] = self.calibration.source

    async def run(self, publish: Publish) -> None:
        opts = self.options
        host, port = parse_hostport(opts.listen, DEFAULT_PORT)
        assembler = FrameAssembler.from_options(self.name, opts, self.calibration, self.counters)
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[None] = loop.create_future()

        def on_datagram(data: bytes, host_rx_ns: int) -> None:
            try:
                frame = assembler.feed(data, host_rx_ns)
            except Exception:  # a decoder bug must not take the daemon down
                self.counters["internal_errors"] += 1
                _LOG.exception("%s: packet handling failed", self.name)
                return
            if frame is not None:
                publish(frame)
                self.mark_published()

        def on_error(exc: Exception) -> None:
            if not failed.done():
                failed.set_exception(DriverError(f"{self.name}: UDP socket error: {exc}"))

        try:
            transport, sock, report = await open_receiver(
                host, port, on_datagram, on_error, rcvbuf=opts.rcvbuf_bytes)
        except OSError as err:
            raise DeviceOpenError(f"{self.name}: cannot listen on {opts.listen}: {err}") from err
        self.notes.update(listen=f"{host}:{sock.getsockname()[1]}",
                          rcvbuf_requested=report.requested, rcvbuf_granted=report.granted,
                          rcvbuf_clamped=report.clamped)
        try:
            while True:
                drops = kernel_drops(sock)
                if drops is not None:
                    self.counters["kernel_drops"] = drops
                done, _ = await asyncio.wait({failed}, timeout=1.0)
                if done:
                    failed.result()
        finally:
            transport.close()
