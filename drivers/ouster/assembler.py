"""Ouster lidar packets -> one PointCloud per frame, keyed by the packets' frame id.

The :class:`FrameAssembler` checks each packet cheaply (size, packet type, CRC where the
firmware writes one, measurement ids), copies it into its row of the open frame's buffer and,
when every packet the column window promises has arrived, or a packet of another frame shows
up, decodes the frame in one vectorised call. A frame with packets missing is still delivered,
``complete=False``, and the missing packets are counted. Disagreements between the packets and
the metadata (size, profile, channel count, columns per frame, frame rate, serial number) are
reported once each, in the log and in ``notes["mismatch"]``, and counted every time.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from typing import Any

import numpy as np

from drivers.ouster import kernels
from drivers.ouster.metadata import RNG19, SensorInfo
from drivers.ouster.protocol import (
    FW2_PLACEHOLDER_CRC,
    PACKET_TYPE_LIDAR,
    RANGE_MASK,
    FrameImage,
    crc64_xz,
    decode_packets,
    frame_points_numpy,
    guess_layouts,
    layout_for,
    make_xyz_lut,
    peek,
)
from edge.messages import Frame, PointCloud, TimeQuality
from edge.stream_time import StreamTimeGate
from edge.timebase import ClockModel, ClockVerdict, judge_sensor_clock

_LOG = logging.getLogger(__name__)

INTERNAL_OSC = "TIME_FROM_INTERNAL_OSC"
LOCKED_MODES = ("TIME_FROM_SYNC_PULSE_IN", "TIME_FROM_PTP_1588")
SHOT_LIMITING = {0: "NORMAL", 1: "IMMINENT", **{k: f"REDUCTION_{(k - 2) * 10}_{(k - 1) * 10}"
                                                for k in range(2, 9)}, 9: "REDUCTION_70_75"}
_INT64_MAX = (1 << 63) - 1


class MismatchLog:
    """Says each kind of disagreement with the metadata once; counts every occurrence.

    A kind is said once it has been seen ``confirm`` times, so that one corrupted packet
    cannot raise a false alarm; a sensor that really disagrees sends hundreds a second.
    """

    def __init__(self, sensor: str, counters: Counter[str], notes: dict[str, Any],
                 confirm: int = 3) -> None:
        self.sensor = sensor
        self.counters = counters
        self.notes = notes
        self.confirm = confirm

    def report(self, kind: str, message: str) -> None:
        key = f"mismatch_{kind}"
        self.counters[key] += 1
        seen: dict[str, str] = self.notes.get("mismatch", {})
        if kind not in seen and self.counters[key] >= self.confirm:
            seen[kind] = message
            self.notes["mismatch"] = seen
            _LOG.warning("%s: packets disagree with the metadata (%s): %s", self.sensor, kind,
                         message)


class SensorClock:
    """The sensor's timestamp mode handed to the timebase; host time when it cannot be trusted.

    TIME_FROM_INTERNAL_OSC counts from power-on, so it always falls back to host time; the
    other modes go through ``judge_sensor_clock`` (locked when synced to PPS or PTP). The host
    fallback offset follows the lower envelope of (receive - sensor) time, so network jitter
    does not shake the frames against each other: it drops at once to a faster packet and
    rises at most ``RISE_PER_S`` per second of sensor time (clock drift and NTP slewing stay
    well under that); a jump of more than ``RESET_NS`` restarts it.
    """

    RISE_PER_S = 1e-3
    RESET_NS = 500_000_000

    def __init__(self, sensor: str, mode: str | None, tolerance_s: float,
                 counters: Counter[str], ahead_of_utc_s: float = 0.0) -> None:
        self.sensor = sensor
        self.mode = mode
        self.tolerance_s = tolerance_s
        self.counters = counters
        self.ahead_ns = int(round(ahead_of_utc_s * 1e9))  # sensor timescale minus UTC
        self._offset: int | None = None
        self._last_sensor_ns = 0
        self._logged = False
        self.timebase: ClockModel | None = None  # the daemon's clock model, when it has one

    def verdict(self, sensor_ns: int, host_rx_ns: int) -> ClockVerdict:
        sensor_ns = min(max(int(sensor_ns), 0), _INT64_MAX)
        if self.mode != INTERNAL_OSC:
            locked = self.mode in LOCKED_MODES
            v = (judge_sensor_clock(sensor_ns - self.ahead_ns, host_rx_ns, self.tolerance_s,
                                    locked=locked) if self.timebase is None else
                 self.timebase.judge(self.sensor, sensor_ns - self.ahead_ns, host_rx_ns, locked,
                                     self.tolerance_s))
            if v.quality != TimeQuality.HOST:
                return ClockVerdict(v.offset_ns - self.ahead_ns, v.quality)
        if self.timebase is not None:  # receive time on the model's UTC
            host_rx_ns = self.timebase.to_utc(host_rx_ns)
        candidate = host_rx_ns - sensor_ns
        if self._offset is None or abs(candidate - self._offset) > self.RESET_NS:
            if self._offset is not None:
                self.counters["clock_resets"] += 1
            self._offset = candidate
        else:
            rise = int(max(sensor_ns - self._last_sensor_ns, 0) * self.RISE_PER_S)
            self._offset = min(self._offset + rise, candidate)
        self._last_sensor_ns = sensor_ns
        if not self._logged:
            self._logged = True
            why = ("the sensor counts from power-on (TIME_FROM_INTERNAL_OSC)"
                   if self.mode == INTERNAL_OSC else
                   f"the sensor clock ({self.mode or 'mode unknown'}) is "
                   f"{(sensor_ns - host_rx_ns) / 1e9:.0f} s from host time")
            _LOG.warning("%s: %s; stamping with host receive time", self.sensor, why)
        return ClockVerdict(self._offset, TimeQuality.HOST)


def utc_lead_s(info: SensorInfo, ptp_utc_offset_s: float = 37.0) -> float:
    """How far the sensor's timescale runs ahead of UTC in its timestamp mode.

    PTP carries TAI (37 s ahead of UTC since 2017; the Ouster HTTP API's time status shows
    ``ptp_1588`` that far ahead of ``realtime``); a sync pulse with NMEA adds the configured
    ``nmea_leap_seconds`` (0 gives UTC).
    """
    if info.timestamp_mode == "TIME_FROM_PTP_1588":
        return ptp_utc_offset_s
    if info.timestamp_mode == "TIME_FROM_SYNC_PULSE_IN":
        try:
            return float(info.config.get("nmea_leap_seconds") or 0)
        except (TypeError, ValueError):
            return 0.0
    return 0.0


def crc_policy(info: SensorInfo, verify: bool = True) -> str:
    """"drop" (fw >= 3 writes a CRC), "placeholder" (fw 2.x footer), "count" (fw unknown), ""."""
    if not verify or info.profile != RNG19:
        return ""
    if info.fw_version is None:
        return "count"
    return "drop" if info.fw_version[0] >= 3 else "placeholder"


class FrameAssembler:
    """Packets in, frames out; malformed packets are counted in ``counters``, never raised.

    A packet whose column time does not fit the stream's (``time_gate``: more than two frame
    periods away) is counted ``stale_or_foreign`` and dropped before it can open or close a
    frame or reach the clock judgement.
    """

    def __init__(self, sensor: str, info: SensorInfo, *, counters: Counter[str] | None = None,
                 notes: dict[str, Any] | None = None, min_range_m: float = 0.0,
                 max_range_m: float = 2000.0, clock_tolerance_s: float = 86_400.0,
                 verify_crc: bool = True, ptp_utc_offset_s: float = 37.0,
                 compiled: bool | None = None) -> None:
        self.sensor = sensor
        self.info = info
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self.notes: dict[str, Any] = notes if notes is not None else {}
        self.mismatch = MismatchLog(sensor, self.counters, self.notes)
        self.clock = SensorClock(sensor, info.timestamp_mode, clock_tolerance_s, self.counters,
                                 utc_lead_s(info, ptp_utc_offset_s))
        self.layout = lay = layout_for(info)
        self.lut = make_xyz_lut(info)
        # The compiled kernel when numba is installed; the numpy path is its reference.
        self.compiled = kernels.AVAILABLE if compiled is None else compiled and kernels.AVAILABLE
        self._min_mm = max(1, int(round(min_range_m * 1000)))
        self._max_mm = int(round(max_range_m * 1000))
        self._crc = crc_policy(info, verify_crc)
        w, cpp = info.columns_per_frame, info.columns_per_packet
        self._width, self._cpp = w, cpp
        self._packets = info.packets_per_frame
        a, b = info.column_window
        window = np.arange(a, b + 1) if a <= b else np.r_[np.arange(a, w), np.arange(0, b + 1)]
        self._expected = np.zeros(self._packets, dtype=bool)
        self._expected[np.unique(window // cpp)] = True
        self._n_expected = int(self._expected.sum())
        self._buf = np.empty((self._packets, lay.size), dtype=np.uint8)
        self._rows = memoryview(self._buf.data).cast("B")  # plain slice copies: cheapest
        self._have = bytearray(self._packets)  # per packet index: 1 once it arrived
        self._expected_b = self._expected.astype(np.uint8).tobytes()
        self._n = 0  # packets in the open frame
        self._n_in_window = 0  # of which the column window expects
        self._fid: int | None = None
        self._last_fid: int | None = None  # the frame delivered last
        self._recent: deque[int] = deque(maxlen=4)
        self._last_rx = 0
        self._last_ts = 0
        self._alerts: dict[str, int] = {}
        # Per-packet offsets, resolved once: feed runs for every datagram.
        self._size = lay.size
        self._fid_at = lay.frame_id_offset
        self._mid_at = (lay.mid_offset(0), lay.mid_offset(cpp - 1))
        self._ts_at = lay.mid_offset(cpp - 1) - 8
        # A packet more than two frames from the stream's time is stale or foreign.
        self.time_gate = StreamTimeGate(sensor, self.counters, int(2e9 / info.fps))

    def packet_time(self, payload: bytes) -> int | None:
        """The sensor time of a lidar packet of this layout; None when it is not one
        (what the driver learns the sensor's address from)."""
        if len(payload) != self._size:
            return None
        if self._fid_at == 2 and payload[0] | payload[1] << 8 != PACKET_TYPE_LIDAR:
            return None
        at, at_last = self._mid_at
        first = payload[at] | payload[at + 1] << 8
        if first % self._cpp or first >= self._width or \
                payload[at_last] | payload[at_last + 1] << 8 != first + self._cpp - 1:
            return None
        return int.from_bytes(payload[self._ts_at:self._ts_at + 8], "little")

    @property
    def open(self) -> bool:
        """Whether a frame has packets waiting."""
        return self._n > 0

    def feed(self, payload: bytes, host_rx_ns: int) -> list[PointCloud]:
        """Take one lidar datagram; return the frames it completes (usually none)."""
        c = self.counters
        c["packets"] += 1
        if len(payload) != self._size:
            self._wrong_size(payload)
            return []
        if self._fid_at == 2:  # a packet header: RNG19
            if payload[0] | payload[1] << 8 != PACKET_TYPE_LIDAR:
                c["rejected_packet_type"] += 1
                return []
            if self._crc and not self._crc_passes(payload):
                return []
        fid = payload[self._fid_at] | payload[self._fid_at + 1] << 8
        at, at_last = self._mid_at
        first = payload[at] | payload[at + 1] << 8
        last = payload[at_last] | payload[at_last + 1] << 8
        if first % self._cpp or last != first + self._cpp - 1:
            c["rejected_measurement_id"] += 1
            return []
        if first >= self._width:
            c["rejected_measurement_id"] += 1
            self.mismatch.report(
                "columns_per_frame",
                f"measurement ids reach {last}, but the metadata says {self._width} columns "
                f"per frame ({self.info.lidar_mode}): the sensor's lidar_mode differs")
            return []
        ts = int.from_bytes(payload[self._ts_at:self._ts_at + 8], "little")
        if not self.time_gate.admit(ts, host_rx_ns):  # before it can open or close a frame
            return []
        out: list[PointCloud] = []
        if fid != self._fid:
            if fid in self._recent:
                c["late_packets"] += 1
                return []
            if self._n:
                out.append(self._emit())
            self._start(fid)
        index = first // self._cpp
        have = self._have
        if have[index]:
            c["duplicates"] += 1
            return out
        size = self._size
        self._rows[index * size:(index + 1) * size] = payload
        have[index] = 1
        self._n += 1
        self._n_in_window += self._expected_b[index]
        c["accepted"] += 1
        self._last_rx = host_rx_ns
        self._last_ts = ts
        if self._n_in_window == self._n_expected:
            out.append(self._emit())
        return out

    def flush(self) -> PointCloud | None:
        """The open frame as it stands (None when nothing is buffered)."""
        return self._emit() if self._n else None

    # -- checks ----------------------------------------------------------------------------------

    def _crc_passes(self, payload: bytes) -> bool:
        stored = int.from_bytes(payload[-8:], "little")
        if self._crc == "placeholder" and stored == FW2_PLACEHOLDER_CRC:
            self.counters["crc_placeholder"] += 1
            return True
        if crc64_xz(memoryview(payload)[:-8]) == stored:
            self.counters["crc_ok"] += 1
            return True
        self.counters["crc_mismatch"] += 1
        if self._crc == "drop":
            self.counters["rejected_crc"] += 1
            return False
        return True

    def _wrong_size(self, payload: bytes) -> None:
        self.counters["rejected_size"] += 1
        lay = self.layout
        for guess in guess_layouts(len(payload)) + guess_layouts(len(payload), 8):
            _, first, last = peek(payload, guess)
            if first % guess.columns or last != first + guess.columns - 1:
                continue  # not even shaped like a lidar packet
            kind = ("profile" if guess.profile != lay.profile else
                    "columns_per_packet" if guess.columns != lay.columns else "channels")
            self.mismatch.report(
                kind,
                f"{len(payload)}-byte packets look like {guess.profile} with "
                f"{guess.channels} channels and {guess.columns} columns per packet, but the "
                f"metadata ({self.info.describe()}) means {lay.size}-byte {lay.profile} "
                f"packets with {lay.channels} channels and {lay.columns} columns; dropped")
            return

    def _check_frame(self, image: FrameImage) -> None:
        """Frame rate from the column times; serial, init id and alert state of the header."""
        info = self.info
        cols = np.flatnonzero(image.valid_columns)
        if len(cols) >= 2 * self._cpp:
            # The median column step: one corrupted timestamp does not move it.
            steps = np.diff(image.timestamp[cols].view(np.int64)) / np.diff(cols)
            period = float(np.median(steps)) * self._width
            expected = 1e9 / info.fps
            if not 0.8 < period / expected < 1.25:
                self.mismatch.report(
                    "frame_rate",
                    f"columns arrive every {period / self._width / 1e3:.1f} us: "
                    f"{self._width} columns take {period / 1e6:.1f} ms, but the metadata "
                    f"says {info.lidar_mode} ({expected / 1e6:.1f} ms per frame)")
        if self.layout.legacy:
            return
        # Only when no packet of the frame agrees: a flipped bit in one header is not a sensor.
        sn = int(image.prod_sn[-1])
        if info.prod_sn.isdigit() and (image.prod_sn != int(info.prod_sn)).all():
            self.mismatch.report("serial", f"packets come from serial {sn}, the metadata "
                                           f"describes {info.prod_sn}")
        init = int(image.init_id[-1])
        if info.initialization_id is not None and (
                image.init_id != info.initialization_id).all():
            self.mismatch.report("init_id", f"init_id {init} differs from the metadata's "
                                            f"{info.initialization_id}: the sensor was "
                                            "re-initialised since it was read")
        for name, values in (("shot_limiting", image.shot_limiting),
                             ("thermal_shutdown", image.thermal_shutdown)):
            level = int(values.max(initial=0))
            if level != self._alerts.get(name, 0):
                text = SHOT_LIMITING.get(level, str(level)) if name == "shot_limiting" else (
                    "IMMINENT" if level else "NORMAL")
                self.notes[name] = text
                (_LOG.warning if level else _LOG.info)("%s: %s %s", self.sensor, name, text)
                self._alerts[name] = level

    # -- frames ----------------------------------------------------------------------------------

    def _start(self, fid: int) -> None:
        if self._last_fid is not None:
            gap = (fid - self._last_fid - 1) & 0xFFFF
            if 0 < gap < 1000:
                self.counters["frames_lost"] += gap
        self._fid = fid

    def _emit(self) -> PointCloud:
        c = self.counters
        have = np.frombuffer(self._have, dtype=bool)
        complete = self._n_in_window == self._n_expected
        rows = self._buf if self._n == self._packets else self._buf[have]
        if self.compiled:  # the kernel reads range and reflectivity from the packets itself
            image = decode_packets(rows, self.layout, self._width, ())
        else:
            image = decode_packets(rows, self.layout, self._width, ("range", "reflectivity"))
        if image.bad_columns:
            c["columns_bad_measurement_id"] += image.bad_columns
        if not self.compiled:
            pts = frame_points_numpy(image, self.lut, self._min_mm, self._max_mm)
        self._check_frame(image)
        verdict = self.clock.verdict(self._last_ts, self._last_rx)
        if self.compiled:
            lay, lut = self.layout, self.lut
            xyz, t_ns, intensity, channel, _ = kernels.packets_cloud_kernel(
                rows, lay.legacy, lay.channels, lay.columns, self._width,
                RANGE_MASK[lay.profile], self._min_mm, min(self._max_mm, 0xFFFFFFFF),
                lut.direction, lut.offset, verdict.offset_ns)
        else:
            xyz, t_ns, channel = pts.xyz, pts.t_sensor_ns, pts.channel
            t_ns += verdict.offset_ns
            intensity = pts.reflectivity.astype(np.float32)
        stamp = int(t_ns.min()) if len(t_ns) else min(self._last_ts, _INT64_MAX) + \
            verdict.offset_ns
        fid = self._fid if self._fid is not None else 0
        c["frames"] += 1
        if not complete:
            c["frames_incomplete"] += 1
            c["packets_missing"] += int((self._expected & ~have).sum())
        if verdict.quality == TimeQuality.HOST:
            c["clock_host_frames"] += 1
        self._recent.append(fid)
        self._last_fid = fid
        self._fid = None
        self._have[:] = bytes(self._packets)
        self._n = self._n_in_window = 0
        return PointCloud(
            sensor=self.sensor, stamp_ns=stamp, xyz=xyz, t_ns=t_ns,
            intensity=intensity, channel=channel,
            return_id=np.zeros(len(t_ns), dtype=np.uint8), frame=Frame.SENSOR,
            time_quality=verdict.quality, frame_id=fid, complete=complete)
