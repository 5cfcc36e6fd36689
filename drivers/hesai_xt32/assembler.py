"""XT32 frame assembly and the stream decoder that the live driver and replay share.

:class:`FrameAssembler` checks each packet cheaply, keeps the raw payloads of the open
rotation and, when the azimuth crosses the cut angle, decodes the whole rotation in one
vectorised call (``protocol.decode_packets``). :class:`Xt32Decoder` puts it together with the
GPS packet decoder behind the ``feed(stream, payload, rx_ns)`` contract of
``edge.driver.Decoder`` and watches the settings the packets reveal.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
from collections import Counter
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.hesai_xt32.calibration import CalibrationError, Xt32Calibration, parse_angles
from drivers.hesai_xt32.gps import GpsDecoder, GpsPacket
from drivers.hesai_xt32.protocol import (
    FULL_TURN,
    N_CHANNELS,
    PACKET_SIZE,
    PREFIX,
    RETURN_MODES,
    decode_packets,
    inspect_packet,
)
from edge.messages import Frame, Message, PointCloud, TimeQuality
from edge.stream_time import StreamTimeGate
from edge.timebase import ClockModel, judge_sensor_clock

if TYPE_CHECKING:
    from drivers.hesai_xt32.driver import Xt32Options

_LOG = logging.getLogger(__name__)
# Sequence gaps up to this many packets (about 3 minutes of dual return) count as lost.
MAX_LOSS_GAP = 1_000_000
LAYOUT_EVIDENCE = 10  # packets of another layout before it is reported


@dataclasses.dataclass(frozen=True)
class FrameStats:
    """What the packets of the last emitted rotation said about the sensor's settings."""

    return_mode: int  # the packets' return-mode byte (the most common one)
    rpm: int  # median motor speed field
    packets: int  # packets in the rotation (the shared cut packet counted once)


class FrameAssembler:
    """Packets in, one PointCloud per rotation out; malformed packets are counted, not raised.

    A rotation ends at the packet whose block azimuth crosses ``cut_azimuth_deg``. That
    packet is decoded with the rotation it closes and again with the one it opens: each
    point goes to the rotation its corrected azimuth falls in, as in nebula.
    ``clock_locked`` (set from the GPS packets' PPS flag) makes plausible sensor times GNSS.
    A packet whose time does not fit the stream (``time_gate``) is counted and dropped before
    it can touch the rotation, the sequence check or the clock judgement.
    """

    def __init__(
        self,
        sensor: str,
        calibration: Xt32Calibration,
        options: Xt32Options | None = None,
        *,
        counters: Counter[str] | None = None,
        max_packets: int = 4000,
        compiled: bool | None = None,
    ) -> None:
        if options is None:
            from drivers.hesai_xt32.driver import Xt32Options  # the driver module imports this one

            options = Xt32Options()
        o = options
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
        # The compiled kernel when numba is installed (None: whatever decode_packets picks).
        self.compiled = compiled
        self._payloads: list[bytes] = []
        self._last_rx_ns = 0
        self._start_prev_az: int | None = None  # block azimuth before the buffer's first packet
        self._from_crossing = False  # the buffer starts at a cut crossing (a whole rotation)
        self._complete = True
        self._last_az: int | None = None
        self._last_seq: int | None = None
        self._frame_id = 0
        self._host_clock_logged = False
        self.clock_locked = False
        self.timebase: ClockModel | None = None  # the driver's clock model, when it has one
        self.last_stats: FrameStats | None = None
        # A packet more than two rotations from the stream's time is stale or foreign.
        self.time_gate = StreamTimeGate(sensor, self.counters,
                                        int(2 * 60e9 / (o.rpm or 600)))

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
        reason, _, last_az, seq, t_ns = inspect_packet(payload)
        if reason is not None:
            counters[f"rejected_{reason}"] += 1
            return None
        if not self.time_gate.admit(t_ns, host_rx_ns):  # before it can touch sequence or cut
            return None
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFFFFFFFF
            if gap == 0xFFFFFFFF:  # the same sequence number again
                counters["duplicates"] += 1
                return None
            if gap:
                counters["sequence_gaps"] += 1
                if gap <= MAX_LOSS_GAP:
                    counters["packets_lost"] += gap
                else:  # a restart, a corrupted number or a long outage: not a count of losses
                    counters["sequence_jumps"] += 1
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
        # Every buffered packet passed inspect_packet: no second validation.
        pts = decode_packets(b"".join(self._payloads), self.calibration,
                             prev_azimuth=self._start_prev_az, only_turn=only_turn,
                             validated=True, compiled=self.compiled,
                             **self._decode_args)  # type: ignore[arg-type]
        times = pts.packet_time_ns
        sensor_ns = int(times[-1]) if len(times) else self._last_rx_ns
        if self.timebase is not None:
            verdict = self.timebase.judge(self.sensor, sensor_ns, self._last_rx_ns,
                                          self.clock_locked, self._tolerance_s)
        else:
            verdict = judge_sensor_clock(sensor_ns, self._last_rx_ns, self._tolerance_s,
                                         locked=self.clock_locked)
        t_ns = pts.t_ns
        if verdict.quality == TimeQuality.HOST:
            t_ns += verdict.offset_ns
            self.counters["clock_host_frames"] += 1
            if not self._host_clock_logged:
                _LOG.warning("%s: sensor clock %.0f s from host time; using host receive time",
                             self.sensor, (sensor_ns - self._last_rx_ns) / 1e9)
                self._host_clock_logged = True
        stamp = int(t_ns.min()) if len(t_ns) else sensor_ns + verdict.offset_ns
        if len(pts.return_mode):
            self.last_stats = FrameStats(
                int(np.bincount(pts.return_mode).argmax()), int(np.median(pts.motor_rpm)),
                len(self._payloads) - (1 if self._from_crossing and only_turn == -2 else 0))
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


def _nominal_rpm(rpm: int) -> int:
    return 1200 if rpm > 900 else 600


class Xt32Decoder:
    """Raw XT32 streams -> messages: "points" into a FrameAssembler, "gps" into the GPS decoder,
    and "calibration" (the CSV the live driver read over PTC, tapped for recordings) replaces
    the angle corrections from then on.

    A locked PPS flag in the GPS packets (seen within the last few seconds of receive time)
    makes the point clouds' plausible sensor time GNSS quality. The settings the packets
    reveal (return mode, spin rate, channel count) are compared with the configured ones and
    with the previous rotation's; each difference is logged and noted once.
    """

    def __init__(self, sensor: str, options: Xt32Options, calibration: Xt32Calibration,
                 counters: Counter[str] | None = None, notes: dict[str, Any] | None = None
                 ) -> None:
        self.sensor = sensor
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self.notes: dict[str, Any] = notes if notes is not None else {}
        self.assembler = FrameAssembler(sensor, calibration, options, counters=self.counters)
        self.gps = GpsDecoder(self.counters)
        self.expected_mode = options.return_mode
        self.expected_rpm = options.rpm
        self.mode: str | None = None  # what the packets say
        self.rpm: int | None = None  # nominal (600/1200)
        self._reported: set[tuple[Any, ...]] = set()
        self._layouts: Counter[int] = Counter()  # Hesai packets seen per other laser count
        self._locked_note: bool | None = None

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        if stream == "points":
            self.assembler.clock_locked = self.gps.locked(rx_ns)
            frame = self.assembler.feed(payload, rx_ns)
            if len(payload) != PACKET_SIZE or payload[6] != N_CHANNELS:
                self._check_layout(payload)
            if frame is None:
                return []
            if self.assembler.last_stats is not None:
                self._check_stats(self.assembler.last_stats)
            self.notes["time_quality"] = frame.time_quality.name
            return [frame]
        if stream == "gps":
            pkt = self.gps.feed(payload, rx_ns)
            if pkt is not None:
                self._note_gps(pkt)
            return []
        if stream == "calibration":  # the angle file the live driver read over PTC
            try:
                el, az = parse_angles(payload.decode("utf-8"), "recorded PTC calibration")
            except (UnicodeDecodeError, CalibrationError):
                self.counters["calibration_rejected"] += 1
                return []
            old = self.assembler.calibration
            self.assembler.calibration = Xt32Calibration(el, az, old.firetime_us,
                                                         "recorded PTC calibration")
            return []
        self.counters["unknown_stream"] += 1
        return []

    def flush(self) -> list[PointCloud]:
        """The open rotation, as an incomplete frame (the end of a replay)."""
        frame = self.assembler.flush()
        return [] if frame is None else [frame]

    @property
    def period_s(self) -> float:
        """One rotation, from the packets' spin rate, else the configured one, else 600 rpm."""
        return 60.0 / (self.rpm or self.expected_rpm or 600)

    def report(self, key: tuple[Any, ...], kind: str, message: str) -> None:
        """Log and note ``message`` the first time ``key`` is seen."""
        if key in self._reported:
            return
        self._reported.add(key)
        self.counters["mismatch_reports"] += 1
        _LOG.warning("%s: %s", self.sensor, message)
        self.notes.setdefault("mismatch", {})[kind] = message

    def check_sensor_config(self, return_mode: str, spin_rate: int) -> None:
        """Compare the settings the sensor reports over PTC with the configured ones."""
        if self.expected_mode is not None and return_mode != self.expected_mode:
            self.report(("ptc_mode", return_mode), "return_mode",
                        f"the sensor is set to return mode {return_mode} (PTC), "
                        f"configured {self.expected_mode}")
        if self.expected_rpm is not None and spin_rate != self.expected_rpm:
            self.report(("ptc_rpm", spin_rate), "rpm", f"the sensor is set to {spin_rate} rpm "
                        f"(PTC), configured {self.expected_rpm}")

    def _check_stats(self, stats: FrameStats) -> None:
        mode = RETURN_MODES.get(stats.return_mode, f"0x{stats.return_mode:02x}")
        rpm = _nominal_rpm(stats.rpm)
        self.notes.update(return_mode=mode, rpm=stats.rpm, packets_per_frame=stats.packets)
        if self.expected_mode is not None and mode != self.expected_mode:
            self.report(("mode", mode), "return_mode", f"the sensor sends return mode {mode} "
                        f"(0x{stats.return_mode:02x}), configured {self.expected_mode}")
        elif self.mode is not None and mode != self.mode:
            self.report(("mode", self.mode, mode), "return_mode",
                        f"return mode changed from {self.mode} to {mode}")
        if self.expected_rpm is not None and rpm != self.expected_rpm:
            self.report(("rpm", rpm), "rpm", f"the sensor spins at {stats.rpm} rpm, "
                        f"configured {self.expected_rpm}")
        elif self.rpm is not None and rpm != self.rpm:
            self.report(("rpm", self.rpm, rpm), "rpm",
                        f"spin rate changed from {self.rpm} to {rpm} rpm")
        self.mode, self.rpm = mode, rpm

    def _check_layout(self, payload: bytes) -> None:
        """Hesai packets of another layout (an XT16, a QT, ...): say so once, after a few,
        so that a corrupted packet alone does not."""
        if len(payload) >= 8 and payload[:4] == PREFIX and payload[6] != N_CHANNELS:
            lasers = payload[6]
            self._layouts[lasers] += 1
            if self._layouts[lasers] == LAYOUT_EVIDENCE:
                self.report(("channels", lasers), "channels",
                            f"the sensor sends {lasers}-channel packets ({len(payload)} bytes); "
                            f"this driver decodes the {N_CHANNELS}-channel XT32")

    def _note_gps(self, pkt: GpsPacket) -> None:
        if pkt.pps_locked != self._locked_note:  # log the changes, not every packet
            _LOG.info("%s: GPS PPS %s", self.sensor, "locked" if pkt.pps_locked else "not locked")
            self._locked_note = pkt.pps_locked
        when = (None if pkt.t_ns is None else dt.datetime.fromtimestamp(
            pkt.t_ns / 1e9, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
        self.notes["gps"] = {"pps_locked": pkt.pps_locked, "time": when, "status": pkt.status,
                             "sentence": pkt.sentence_type, "fix": pkt.fix_valid}
