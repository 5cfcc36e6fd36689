"""Hesai Pandar XT32 point-cloud packets (protocol 6.1, 1080 bytes): pure, vectorised decoding.

Layout, formulas and the nebula behaviours we reproduce are in
``shared/reference/lidar-formats.md`` section 2. Many packets are decoded in one call through a
numpy structured view; there is no per-point or per-packet Python loop in the numeric part.

Axes: the Hesai native frame is x right, y forward (0 deg azimuth), z up, azimuth clockwise
seen from above. Output defaults to the sensor FRD frame: x_frd = y, y_frd = x, z_frd = -z.
"""

from __future__ import annotations

import calendar
import struct
import threading
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from drivers.hesai_xt32 import kernels
from drivers.hesai_xt32.calibration import Xt32Calibration

PACKET_SIZE = 1080
N_BLOCKS = 8
N_CHANNELS = 32
SLOTS = N_BLOCKS * N_CHANNELS  # 256 (block, channel) returns per packet
FULL_TURN = 36000  # azimuth units (0.01 deg) per revolution
PREFIX = b"\xee\xff\x06\x01"  # SOP 0xEE 0xFF, protocol 6.1

RETURN_MODES: dict[int, str] = {
    0x33: "first", 0x37: "strongest", 0x38: "last",
    0x39: "last_strongest", 0x3B: "first_last", 0x3C: "first_strongest",
}
DUAL_MODES = (0x39, 0x3B, 0x3C)

# Nebula's XT32 limits (pandar_xt32.hpp MIN_RANGE / MAX_RANGE); the ground truth used them.
DEFAULT_MIN_RANGE_M = 0.05
DEFAULT_MAX_RANGE_M = 120.0

UNIT = np.dtype([("distance", "<u2"), ("reflectivity", "u1"), ("confidence", "u1")])
BLOCK = np.dtype([("azimuth", "<u2"), ("units", UNIT, (N_CHANNELS,))])
PACKET = np.dtype([
    ("sop", "u1", (2,)), ("version_major", "u1"), ("version_minor", "u1"),
    ("reserved0", "u1", (2,)), ("laser_num", "u1"), ("block_num", "u1"),
    ("first_block_return", "u1"), ("dis_unit", "u1"), ("return_num", "u1"), ("flags", "u1"),
    ("blocks", BLOCK, (N_BLOCKS,)), ("reserved1", "u1", (9,)), ("shutdown", "u1"),
    ("return_mode", "u1"), ("motor_rpm", "<u2"), ("utc", "u1", (6,)),
    ("timestamp_us", "<u4"), ("factory", "u1"), ("udp_sequence", "<u4"),
])
assert PACKET.itemsize == PACKET_SIZE

# Rejection reasons, by code (0 = accepted).
REASONS = ("ok", "short", "long", "bad_sop", "bad_version", "bad_layout",
           "bad_return_mode", "bad_dis_unit", "bad_azimuth", "bad_time")
_CODE = {name: i for i, name in enumerate(REASONS)}

_MODE_KNOWN = np.zeros(256, dtype=bool)
_MODE_KNOWN[list(RETURN_MODES)] = True
_MODE_DUAL = np.zeros(256, dtype=bool)
_MODE_DUAL[list(DUAL_MODES)] = True

# Point time = packet time + block offset [dual][block] + channel * 1512 ns
# (nebula PandarXT32::get_packet_relative_point_time_offset):
# t = T + 5632 - 50000 * ((7 - b) div n_ret) + 368 + 1512 * c.
_BLOCK_TIME_NS = np.array([[5632 + 368 - 50000 * ((7 - b) // n_ret) for b in range(N_BLOCKS)]
                           for n_ret in (1, 2)], dtype=np.int64)
_CHANNEL_TIME_NS = 1512
_ODD_BLOCK = (np.arange(N_BLOCKS) & 1).astype(bool)
_UNIT_CIRCLE = np.exp(1j * np.arange(FULL_TURN) * (np.pi / 18000.0)).astype(np.complex64)

_HEAD = struct.Struct("<2sBB2xBBBBBB")
_TAIL = struct.Struct("<9xBBH6BIBI")
_AZ0 = struct.Struct("<H")
_BLOCK_AZ = struct.Struct("<" + "H128x" * (N_BLOCKS - 1) + "H")  # from offset 12


class Xt32Header(NamedTuple):
    """Header and tail fields of one packet (cheap: two struct unpacks)."""

    version: tuple[int, int]
    laser_num: int
    block_num: int
    first_block_return: int
    dis_unit_mm: int
    return_num: int
    flags: int
    shutdown: int
    return_mode: int
    motor_rpm: int
    utc: tuple[int, int, int, int, int, int]
    timestamp_us: int
    factory: int
    udp_sequence: int
    azimuth: int  # block 0 azimuth, 0.01 deg

    @property
    def dual(self) -> bool:
        return self.return_mode in DUAL_MODES

    @property
    def time_ns(self) -> int:
        return packet_time_ns(self.utc, self.timestamp_us)


def parse_header(payload: bytes) -> Xt32Header:
    """Header/tail fields of a 1080-byte packet (not validated; see :func:`check_packet`)."""
    if len(payload) < PACKET_SIZE:
        raise ValueError(f"XT32 packet is {PACKET_SIZE} bytes, got {len(payload)}")
    sop, vmaj, vmin, lasers, blocks, fbr, dis, rnum, flags = _HEAD.unpack_from(payload, 0)
    sd, mode, rpm, *rest = _TAIL.unpack_from(payload, 1052)
    utc, ts_us, factory, seq = tuple(rest[:6]), rest[6], rest[7], rest[8]
    return Xt32Header((vmaj, vmin), lasers, blocks, fbr, dis, rnum, flags, sd, mode, rpm,
                      utc, ts_us, factory, seq, _AZ0.unpack_from(payload, 12)[0])


def block_azimuths(payload: bytes) -> tuple[int, ...]:
    """The 8 block azimuths (0.01 deg) of one packet."""
    return _BLOCK_AZ.unpack_from(payload, 12)


def packet_time_ns(utc: tuple[int, ...] | bytes, timestamp_us: int) -> int:
    """UTC ns of a packet from its date bytes and µs field.

    Year byte 0 is the Hesai SDK quirk: bytes 2..5 then hold big-endian Unix seconds.
    """
    y, mo, d, h, mi, s = utc
    if y == 0:
        secs = int.from_bytes(bytes(utc[2:6]), "big")
    else:
        secs = calendar.timegm((1900 + y, mo, d, h, mi, s, 0, 0, 0))
    return secs * 1_000_000_000 + timestamp_us * 1000


# What the frame assembler needs from one packet: (reason or None, first block azimuth,
# last block azimuth, UDP sequence, packet time ns or 0 when rejected). A plain tuple: a
# NamedTuple costs more than the unpack.
PacketCheck = tuple[str | None, int, int, int, int]


@lru_cache(maxsize=64)
def _hour_s(year: int, month: int, day: int, hour: int) -> int:
    """Unix seconds at the start of an hour (packets share it for an hour: cached)."""
    return calendar.timegm((1900 + year, month, day, hour, 0, 0, 0, 0, 0))

_MODES = frozenset(RETURN_MODES)
_DUALS = frozenset(DUAL_MODES)
# prefix, lasers, blocks, dis_unit, return_num, 8 azimuths, mode, utc[6], µs, sequence
_FIELDS = struct.Struct("<4s2xBBxBBx" + "H128x" * N_BLOCKS + "10xB2x6BIxI")
assert _FIELDS.size == PACKET_SIZE


# The header bytes 0..10 (SOP, version, reserved, lasers, blocks, first block return,
# dis_unit, return_num) that passed the checks, each with the return modes that fit its
# return_num, and the (year, month, day, hour) bytes already converted: a sensor sends one or
# two such headers and a new hour once an hour, so one unpack and two dict look-ups check them.
_GOOD_HEADS: dict[bytes, frozenset[int]] = {}
_HOURS: dict[bytes, int] = {}
_SINGLES = _MODES - _DUALS
# header[11], 8 azimuths, mode, utc[0:4], minute, second, µs, sequence
_FAST = struct.Struct("<11sx" + "H128x" * (N_BLOCKS - 1) + "H128x10xB2x4sBBIxI")
assert _FAST.size == PACKET_SIZE


def inspect_packet(payload: bytes) -> PacketCheck:
    """Validate one packet (the scalar twin of :func:`validate_packets`) and pick its
    first/last block azimuth and UDP sequence number.

    The common case (a header already seen valid, an hour already converted) is one unpack
    and two dict look-ups; anything else takes the full check, which learns them.
    """
    if len(payload) == PACKET_SIZE:
        f = _FAST.unpack(payload)
        modes = _GOOD_HEADS.get(f[0])
        hour = _HOURS.get(f[10])
        if (modes is not None and hour is not None and f[9] in modes
                and max(f[1:9]) < FULL_TURN and f[11] < 60 and f[12] < 61 and f[13] < 1_000_000):
            return (None, f[1], f[8], f[14],
                    (hour + f[11] * 60 + f[12]) * 1_000_000_000 + f[13] * 1000)
    return _inspect_full(payload)


def _inspect_full(payload: bytes) -> PacketCheck:
    """:func:`inspect_packet` field by field; learns the valid headers for the fast path."""
    n = len(payload)
    if n != PACKET_SIZE:
        return ("short" if n < PACKET_SIZE else "long", 0, 0, 0, 0)
    f = _FIELDS.unpack(payload)
    mode = f[13]
    if (f[0] == PREFIX and f[1] == N_CHANNELS and f[2] == N_BLOCKS and f[3]
            and mode in _MODES and f[4] == (2 if mode in _DUALS else 1)
            and max(f[5:13]) < FULL_TURN and f[20] < 1_000_000
            and (f[14] == 0 or (1 <= f[15] <= 12 and 1 <= f[16] <= 31 and f[17] < 24
                                and f[18] < 60 and f[19] < 61))):
        if len(_GOOD_HEADS) > 16 or len(_HOURS) > 64:  # odd packets must not grow them
            _GOOD_HEADS.clear()
            _HOURS.clear()
        _GOOD_HEADS[payload[:11]] = _DUALS if f[4] == 2 else _SINGLES
        if f[14]:
            hour = _hour_s(f[14], f[15], f[16], f[17])
            _HOURS[payload[1065:1069]] = hour
            secs = hour + f[18] * 60 + f[19]
        else:  # year 0: bytes 2..5 are big-endian Unix seconds
            secs = f[16] << 24 | f[17] << 16 | f[18] << 8 | f[19]
        return None, f[5], f[12], f[21], secs * 1_000_000_000 + f[20] * 1000  # the common case
    prefix, lasers, blocks, dis, n_ret, *az, mode, y, mo, d, h, mi, s, us, seq = f
    if prefix != PREFIX:
        reason = "bad_sop" if prefix[:2] != PREFIX[:2] else "bad_version"
    elif lasers != N_CHANNELS or blocks != N_BLOCKS:
        reason = "bad_layout"
    elif mode not in _MODES or n_ret != (2 if mode in _DUALS else 1):
        reason = "bad_return_mode"
    elif dis == 0:
        reason = "bad_dis_unit"
    elif max(az) >= FULL_TURN:
        reason = "bad_azimuth"
    else:
        reason = "bad_time"
    return reason, az[0], az[-1], seq, 0


def check_packet(payload: bytes) -> str | None:
    """Why a single packet would be rejected (a key of REASONS), or None when it is valid."""
    return inspect_packet(payload)[0]


def as_bytes(buf: bytes | bytearray | memoryview | np.ndarray) -> npt.NDArray[np.uint8]:
    """Concatenated packets, or an (n, 1080) uint8 array, as an (n, 1080) uint8 array."""
    if isinstance(buf, np.ndarray):
        arr = np.ascontiguousarray(buf.view(np.uint8) if buf.dtype == PACKET else buf)
        if arr.dtype != np.uint8:
            raise ValueError(f"expected uint8 packets, got {arr.dtype}")
        return arr.reshape(-1, PACKET_SIZE)
    if len(buf) % PACKET_SIZE:
        raise ValueError(f"buffer length {len(buf)} is not a multiple of {PACKET_SIZE}")
    return np.frombuffer(buf, dtype=np.uint8).reshape(-1, PACKET_SIZE)


def as_packets(buf: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """A (n,) structured PACKET view of the same data."""
    return as_bytes(buf).view(PACKET).reshape(-1)


def validate_packets(pk: np.ndarray) -> npt.NDArray[np.uint8]:
    """Per-packet rejection code (0 = valid), the vectorised twin of :func:`check_packet`."""
    reasons = np.zeros(len(pk), dtype=np.uint8)

    def mark(bad: Any, name: str) -> None:
        reasons[(reasons == 0) & bad] = _CODE[name]

    sop = pk["sop"]
    mark((sop[:, 0] != 0xEE) | (sop[:, 1] != 0xFF), "bad_sop")
    mark((pk["version_major"] != 6) | (pk["version_minor"] != 1), "bad_version")
    mark((pk["laser_num"] != N_CHANNELS) | (pk["block_num"] != N_BLOCKS), "bad_layout")
    mode = pk["return_mode"]
    mark(~_MODE_KNOWN[mode] | (pk["return_num"] != np.where(_MODE_DUAL[mode], 2, 1)),
         "bad_return_mode")
    mark(pk["dis_unit"] == 0, "bad_dis_unit")
    mark((pk["blocks"]["azimuth"] >= FULL_TURN).any(axis=1), "bad_azimuth")
    utc = pk["utc"]
    bad_date = ((utc[:, 1] < 1) | (utc[:, 1] > 12) | (utc[:, 2] < 1) | (utc[:, 2] > 31)
                | (utc[:, 3] > 23) | (utc[:, 4] > 59) | (utc[:, 5] > 60))
    mark((pk["timestamp_us"] >= 1_000_000) | ((utc[:, 0] != 0) & bad_date), "bad_time")
    return reasons


def packet_times_ns(pk: np.ndarray) -> npt.NDArray[np.int64]:
    """Vectorised :func:`packet_time_ns` (days-from-civil instead of timegm)."""
    utc = pk["utc"].astype(np.int64)
    year = 1900 + utc[:, 0]
    mon, day = utc[:, 1], utc[:, 2]
    y = year - (mon <= 2)
    era = y // 400
    yoe = y - era * 400
    doy = (153 * np.where(mon > 2, mon - 3, mon + 9) + 2) // 5 + day - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    days = era * 146097 + doe - 719468
    secs = days * 86400 + utc[:, 3] * 3600 + utc[:, 4] * 60 + utc[:, 5]
    be_secs = (utc[:, 2] << 24) | (utc[:, 3] << 16) | (utc[:, 4] << 8) | utc[:, 5]
    secs = np.where(utc[:, 0] == 0, be_secs, secs)
    return secs * 1_000_000_000 + pk["timestamp_us"].astype(np.int64) * 1000


def native_to_frd(xyz: np.ndarray) -> np.ndarray:
    """Hesai native (x right, y forward, z up) -> FRD; the same map also inverts itself."""
    out = np.empty_like(xyz)
    out[:, 0], out[:, 1], out[:, 2] = xyz[:, 1], xyz[:, 0], -xyz[:, 2]
    return out


frd_to_native = native_to_frd


@dataclass(frozen=True, eq=False)
class Xt32Points:
    """Points of a batch of packets plus the per-packet fields of the accepted packets."""

    xyz: npt.NDArray[np.float32]  # (N, 3) metres in ``frame``
    t_ns: npt.NDArray[np.int64]  # per-point UTC ns (sensor clock)
    reflectivity: npt.NDArray[np.uint8]
    channel: npt.NDArray[np.uint16]  # 0-based laser index
    return_id: npt.NDArray[np.uint8]  # 0 even block (first listed), 1 odd block of a dual pair
    turn: npt.NDArray[np.int32]  # rotation index: cut-azimuth crossings before the point
    reasons: npt.NDArray[np.uint8]  # (n_in,) rejection code per input packet, 0 = accepted
    packet_time_ns: npt.NDArray[np.int64]  # (n_ok,) for the accepted packets
    return_mode: npt.NDArray[np.uint8]
    motor_rpm: npt.NDArray[np.uint16]
    udp_sequence: npt.NDArray[np.uint32]
    n_turns: int  # cut crossings between blocks in the batch
    frame: str = "frd"

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def accepted(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.reasons == 0)

    def rejected_counts(self) -> dict[str, int]:
        codes = np.bincount(self.reasons, minlength=len(REASONS))
        return {REASONS[i]: int(n) for i, n in enumerate(codes) if i and n}

    def points(self, mask: npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> Xt32Points:
        """The same batch with only the points picked by ``mask``."""
        return Xt32Points(self.xyz[mask], self.t_ns[mask], self.reflectivity[mask],
                          self.channel[mask], self.return_id[mask], self.turn[mask],
                          self.reasons, self.packet_time_ns, self.return_mode, self.motor_rpm,
                          self.udp_sequence, self.n_turns, self.frame)


@lru_cache(maxsize=64)
def _raw_limits(dis_unit: int, min_m: float, max_m: float) -> tuple[int, int]:
    """The raw u16 distances [lo, hi] that pass the range clamp, with nebula's float maths."""
    d = np.arange(65536, dtype=np.float32) * (np.float32(dis_unit) / np.float32(1000))
    ok = np.flatnonzero((d >= min_m) & (d <= max_m))
    ok = ok[ok > 0]  # 0 means no return
    return (int(ok[0]), int(ok[-1])) if len(ok) else (1, 0)


class _Scratch(threading.local):
    """Per-thread reusable buffers for decode temporaries.

    Fresh multi-megabyte temporaries cost page faults on every call (glibc hands freed heap
    tops back to the kernel); reusing them takes about a quarter off a rotation's decode.
    """

    def __init__(self) -> None:
        self.bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, n: int, dtype: type | np.dtype) -> np.ndarray:
        buf = self.bufs.get(name)
        if buf is None or buf.size < n or buf.dtype != dtype:
            buf = np.empty(max(n + n // 4, 4096), dtype=dtype)
            self.bufs[name] = buf
        return buf[:n]


_SCRATCH = _Scratch()


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, e) for each pair, without a Python loop."""
    lengths = ends - starts
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.intp)
    shift = np.repeat(starts - np.cumsum(lengths) + lengths, lengths)
    out: np.ndarray = np.arange(total) + shift
    return out


def decode_packets(
    buf: bytes | bytearray | memoryview | np.ndarray,
    calib: Xt32Calibration,
    *,
    min_range_m: float = DEFAULT_MIN_RANGE_M,
    max_range_m: float = DEFAULT_MAX_RANGE_M,
    dual_return_distance_threshold_m: float = 0.0,
    firetime_correction: bool = False,
    cut_azimuth_deg: float = 0.0,
    prev_azimuth: int | None = None,
    only_turn: int | None = None,
    frame: Literal["frd", "native"] = "frd",
    compiled: bool | None = None,
    validated: bool = False,
) -> Xt32Points:
    """Decode many packets at once; invalid packets are skipped and reported in ``reasons``.

    Runs the compiled kernel (:mod:`drivers.hesai_xt32.kernels`) when numba is installed and
    the settings are the default ones (no firetime correction, no dual-return distance
    threshold); otherwise, or with ``compiled=False``, :func:`decode_packets_numpy`, the
    reference, which gives the same arrays. The arguments are those of the numpy path, plus
    ``validated``: every packet already passed :func:`inspect_packet` (the frame assembler's
    case), so the vectorised check is skipped.
    """
    if compiled is None:
        compiled = kernels.AVAILABLE
    if not compiled or firetime_correction or dual_return_distance_threshold_m > 0:
        return decode_packets_numpy(
            buf, calib, min_range_m=min_range_m, max_range_m=max_range_m,
            dual_return_distance_threshold_m=dual_return_distance_threshold_m,
            firetime_correction=firetime_correction, cut_azimuth_deg=cut_azimuth_deg,
            prev_azimuth=prev_azimuth, only_turn=only_turn, frame=frame, validated=validated)
    b8 = as_bytes(buf)
    if validated:
        reasons = np.zeros(len(b8), dtype=np.uint8)
    else:
        reasons = validate_packets(b8.view(PACKET).reshape(-1))
        if not (reasons == 0).all():
            b8 = b8[reasons == 0]
    pk = b8.view(PACKET).reshape(-1)
    n = len(pk)
    dis = pk["dis_unit"]
    values, inverse = np.unique(dis, return_inverse=True)
    lims = np.array([_raw_limits(int(v), min_range_m, max_range_m) for v in values],
                    dtype=np.int64).reshape(-1, 2)
    lo, hi = lims[inverse, 0], lims[inverse, 1]
    scale = (values.astype(np.float32) / np.float32(1000))[inverse]
    dual = _MODE_DUAL[pk["return_mode"]]
    az = pk["blocks"]["azimuth"].reshape(-1).astype(np.intp)
    block_turn, near, near_turns, n_turns = _turns(az, calib, pk["motor_rpm"],
                                                   cut_azimuth_deg, prev_azimuth)
    selected = None
    if only_turn is not None:
        selected = only_turn if only_turn >= 0 else n_turns + 1 + only_turn
    near_row = np.full(n * N_BLOCKS, -1, dtype=np.int32)
    near_row[near] = np.arange(len(near), dtype=np.int32)
    ptime = packet_times_ns(pk)
    block_time = (ptime[:, None] + _BLOCK_TIME_NS[dual.astype(np.intp)]).reshape(-1)
    return_id_of_block = (dual[:, None] & _ODD_BLOCK).view(np.uint8).reshape(-1)
    xyz, t_ns, reflectivity, channel, return_id, turn = kernels.decode_kernel(
        b8, lo, hi, scale, dual, az, block_time, return_id_of_block, block_turn, near_row,
        near_turns, selected, _UNIT_CIRCLE, calib.horizontal, calib.sin_el, frame == "frd")
    return Xt32Points(
        xyz=xyz, t_ns=t_ns, reflectivity=reflectivity, channel=channel, return_id=return_id,
        turn=turn, reasons=reasons, packet_time_ns=ptime, return_mode=pk["return_mode"].copy(),
        motor_rpm=pk["motor_rpm"].copy(), udp_sequence=pk["udp_sequence"].copy(),
        n_turns=n_turns, frame=frame)


def _turns(az: npt.NDArray[np.intp], calib: Xt32Calibration, rpm: np.ndarray,
           cut_azimuth_deg: float, prev_azimuth: int | None
           ) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.intp], npt.NDArray[np.int32], int]:
    """Per block: its rotation index; the blocks near the cut, their per-channel rotation.

    The same arithmetic as :func:`decode_packets_numpy` (no firetime correction).
    """
    cut = int(round(cut_azimuth_deg * 100)) % FULL_TURN
    rel = (az - cut) % FULL_TURN
    first = rel[:1] if prev_azimuth is None else np.array([(prev_azimuth - cut) % FULL_TURN])
    crossings = np.cumsum(np.diff(rel, prepend=first) < -FULL_TURN // 2)
    n_turns = int(crossings[-1]) if len(crossings) else 0
    offset = calib.azimuth_offset_deg
    fire = np.zeros(N_CHANNELS)
    reach = float(offset.max()) + float(fire.max()) * float(rpm.max(initial=0))
    near = np.flatnonzero((rel / 100 + min(float(offset.min()), 0.0) < 0)
                          | (rel / 100 + max(reach, 0.0) >= 360))
    unwrapped = (rel[near] + FULL_TURN * crossings[near]) / 100
    near_az = unwrapped[:, None] + offset + fire * rpm[near >> 3][:, None]
    near_turns = np.floor(near_az / 360).astype(np.int32)
    return crossings.astype(np.int32), near, near_turns, n_turns


def decode_packets_numpy(
    buf: bytes | bytearray | memoryview | np.ndarray,
    calib: Xt32Calibration,
    *,
    min_range_m: float = DEFAULT_MIN_RANGE_M,
    max_range_m: float = DEFAULT_MAX_RANGE_M,
    dual_return_distance_threshold_m: float = 0.0,
    firetime_correction: bool = False,
    cut_azimuth_deg: float = 0.0,
    prev_azimuth: int | None = None,
    only_turn: int | None = None,
    frame: Literal["frd", "native"] = "frd",
    validated: bool = False,
) -> Xt32Points:
    """:func:`decode_packets` in pure numpy (the fallback and the kernel's test oracle).

    ``turn`` counts, for each point, the crossings of the cut azimuth before it in this
    batch: a rotation is the set of points sharing a turn. Like nebula, the cut applies to each
    point's *corrected* azimuth (block azimuth + channel offset), so at the crossing block the
    channels with a negative offset still belong to the previous rotation. ``prev_azimuth`` is
    the block azimuth (0.01 deg) just before the batch, so a crossing at block 0 is seen.
    ``only_turn`` decodes only that rotation; negative values count from the end as in Python
    indexing (-1 is the open rotation after the last crossing, -2 the last completed one).
    """
    b8 = as_bytes(buf)
    if validated:
        reasons = np.zeros(len(b8), dtype=np.uint8)
    else:
        reasons = validate_packets(b8.view(PACKET).reshape(-1))
        if not (reasons == 0).all():
            b8 = b8[reasons == 0]
    pk = b8.view(PACKET).reshape(-1)
    n = len(pk)
    ws = _SCRATCH

    # The 32 units of each block as little-endian u32: distance | reflectivity << 16 | conf << 24.
    units = ws.get("units", n * SLOTS * 4, np.uint8).reshape(n, N_BLOCKS, 128)
    np.copyto(units, b8[:, 12:1052].reshape(n, N_BLOCKS, 130)[:, :, 2:])
    units = units.view("<u4")  # (n, 8, 32)
    raw = units.view("<u2")[..., 0::2]
    keep = ws.get("keep", n * SLOTS, np.bool_).reshape(n, N_BLOCKS, N_CHANNELS)
    tmp = ws.get("keep2", n * SLOTS, np.bool_).reshape(n, N_BLOCKS, N_CHANNELS)
    dis = pk["dis_unit"]
    if n == 0 or (dis == dis[0]).all():
        lo: int | np.ndarray
        hi: int | np.ndarray
        lo, hi = _raw_limits(int(dis[0]) if n else 4, min_range_m, max_range_m)
        scale: np.ndarray | np.float32 = np.float32(dis[0] if n else 4) / np.float32(1000)
    else:
        values, inverse = np.unique(dis, return_inverse=True)
        lims = np.array([_raw_limits(int(v), min_range_m, max_range_m) for v in values])
        lo, hi = lims[inverse, 0][:, None, None], lims[inverse, 1][:, None, None]
        scale = (values.astype(np.float32) / np.float32(1000))[inverse]
    np.greater_equal(raw, lo, out=keep)
    np.less_equal(raw, hi, out=tmp)
    keep &= tmp

    dual = _MODE_DUAL[pk["return_mode"]]
    if n and dual.any():
        u2 = units.reshape(n, 4, 2, N_CHANNELS)
        # Both returns agree in distance and reflectivity: keep only the odd (later) block,
        # as nebula does for ReturnType::IDENTICAL.
        drop = ((u2[:, :, 0] ^ u2[:, :, 1]) & 0x00FFFFFF) == 0
        if dual_return_distance_threshold_m > 0:
            s4 = scale if np.ndim(scale) == 0 else scale[:, None, None]  # type: ignore[index]
            r2 = raw.reshape(n, 4, 2, N_CHANNELS).astype(np.float32)
            drop |= np.abs(r2[:, :, 1] - r2[:, :, 0]) * s4 < dual_return_distance_threshold_m
        drop &= dual[:, None, None]
        keep.reshape(n, 4, 2, N_CHANNELS)[:, :, 0] &= ~drop

    # Turns: unwrap block azimuths relative to the cut; a drop of > 180 deg is a crossing.
    cut = int(round(cut_azimuth_deg * 100)) % FULL_TURN
    az = pk["blocks"]["azimuth"].reshape(-1).astype(np.intp)
    rel = (az - cut) % FULL_TURN
    first = rel[:1] if prev_azimuth is None else np.array([(prev_azimuth - cut) % FULL_TURN])
    crossings = np.cumsum(np.diff(rel, prepend=first) < -FULL_TURN // 2)
    n_turns = int(crossings[-1]) if len(crossings) else 0
    offset = calib.azimuth_offset_deg
    rpm = pk["motor_rpm"]
    fire = calib.firetime_us * 6e-6 if firetime_correction else np.zeros(N_CHANNELS)
    # Only blocks whose corrected azimuths can reach past the cut need a per-channel answer.
    reach = float(offset.max()) + float(fire.max()) * float(rpm.max(initial=0))
    near = np.flatnonzero((rel / 100 + min(float(offset.min()), 0.0) < 0)
                          | (rel / 100 + max(reach, 0.0) >= 360))
    unwrapped = (rel[near] + FULL_TURN * crossings[near]) / 100
    near_az = unwrapped[:, None] + offset + fire * rpm[near >> 3][:, None]
    near_turns = np.floor(near_az / 360).astype(np.int32)  # (len(near), 32)
    if only_turn is not None:
        selected = only_turn if only_turn >= 0 else n_turns + 1 + only_turn
        flat = keep.reshape(-1, N_CHANNELS)
        saved = flat[near] & (near_turns == selected)
        flat &= (crossings == selected)[:, None]
        flat[near] = saved

    idx = np.flatnonzero(keep)
    m = len(idx)
    blk = np.right_shift(idx, 5, out=ws.get("blk", m, np.intp))  # packet * 8 + block
    ch = np.bitwise_and(idx, N_CHANNELS - 1, out=ws.get("ch", m, np.intp))
    u = np.take(units.reshape(-1), idx, out=ws.get("u", m, np.uint32))
    u16 = np.bitwise_and(u, 0xFFFF, out=ws.get("u16", m, np.uint32))
    d = ws.get("d", m, np.float32)
    d[:] = u16
    d *= scale if np.ndim(scale) == 0 else scale[idx >> 8]  # type: ignore[index]
    reflectivity = np.right_shift(u, 16, out=u16).astype(np.uint8)
    channel = ch.astype(np.uint16)

    # Per-block tables, then one gather per point.
    ptime = packet_times_ns(pk)
    block_time = (ptime[:, None] + _BLOCK_TIME_NS[dual.astype(np.intp)]).reshape(-1)
    t_ns = np.take(block_time, blk)
    t_ns += np.multiply(ch, _CHANNEL_TIME_NS, out=ws.get("i64", m, np.int64))
    return_id = np.take((dual[:, None] & _ODD_BLOCK).view(np.uint8).reshape(-1), blk)

    if only_turn is not None:
        turn = np.full(m, selected, dtype=np.int32)
    else:
        turn = np.take(crossings.astype(np.int32), blk)
        if len(near):
            pts = _ranges(np.searchsorted(idx, near * 32), np.searchsorted(idx, near * 32 + 32))
            turn[pts] = near_turns.reshape(-1)[(np.searchsorted(near, blk[pts]) << 5) | ch[pts]]

    xyz = np.empty((m, 3), dtype=np.float32)
    right, fwd = (1, 0) if frame == "frd" else (0, 1)
    if firetime_correction:
        # The laser fires firetime µs after the block starts; the head has turned on by then.
        alpha = np.deg2rad(az[blk] / 100 + offset[ch] + fire[ch] * rpm[idx >> 8])
        horiz = d * calib.cos_el[ch]
        xyz[:, right] = horiz * np.sin(alpha)
        xyz[:, fwd] = horiz * np.cos(alpha)
    else:
        # exp(i*azimuth) * cos(el) * exp(i*offset) = (forward + i*right) per unit distance.
        h = np.take(_UNIT_CIRCLE[az], blk, out=ws.get("h", m, np.complex64))
        h *= np.take(calib.horizontal, ch, out=ws.get("h2", m, np.complex64))
        np.multiply(h.imag, d, out=xyz[:, right])
        np.multiply(h.real, d, out=xyz[:, fwd])
    z = np.take(calib.sin_el, ch, out=ws.get("z", m, np.float32))
    z *= d
    if frame == "frd":
        np.negative(z, out=xyz[:, 2])
    else:
        xyz[:, 2] = z

    return Xt32Points(
        xyz=xyz, t_ns=t_ns, reflectivity=reflectivity, channel=channel, return_id=return_id,
        turn=turn, reasons=reasons, packet_time_ns=ptime, return_mode=pk["return_mode"].copy(),
        motor_rpm=rpm.copy(), udp_sequence=pk["udp_sequence"].copy(), n_turns=n_turns,
        frame=frame)
