"""Ouster lidar and IMU packets (fw 2.x/3.x): pure, vectorised decoding.

Layouts and formulas are in ``shared/reference/lidar-formats.md`` section 1: the LEGACY and the
RNG19_RFL8_SIG16_NIR16 lidar profiles (any channel count, 16 columns per packet), the CRC-64/XZ
footer of fw 3.x, the legacy and ACCEL32_GYRO32_NMEA IMU packets, and ouster-sdk's XYZ formula
(applied to the *staggered* image, column = measurement_id). Many packets decode in one call
through numpy structured views; there is no per-point or per-packet Python loop.

Axes: the Ouster sensor frame is x forward, y left, z up; output is the sensor FRD frame
(x, -y, -z), with the flip folded into the XYZ table.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from drivers.ouster import kernels
from drivers.ouster.crc import FW2_PLACEHOLDER_CRC, crc64_xz, crc64_xz_many, packet_crc_ok
from drivers.ouster.metadata import IMU_NMEA, LEGACY, RNG19, SensorInfo

RANGE_MASK = {LEGACY: 0x000FFFFF, RNG19: 0x0007FFFF}
PACKET_TYPE_LIDAR = 1
MAX_PACKET = 65535
G = 9.80665  # m/s^2 per g

PIXEL = np.dtype([("word", "<u4"), ("reflectivity", "u1"), ("_r5", "u1"), ("signal", "<u2"),
                  ("near_ir", "<u2"), ("_r10", "u1"), ("window", "u1")])
assert PIXEL.itemsize == 12
FIELDS = ("range", "reflectivity", "signal", "near_ir")
__all__ = ["FW2_PLACEHOLDER_CRC", "crc64_xz", "crc64_xz_many", "packet_crc_ok"]  # re-exported


@dataclass(frozen=True)
class PacketLayout:
    """Sizes and offsets of one lidar profile at one channel count."""

    profile: str
    channels: int
    columns: int = 16

    @property
    def legacy(self) -> bool:
        return self.profile == LEGACY

    @property
    def header_size(self) -> int:
        return 0 if self.legacy else 32

    @property
    def col_size(self) -> int:
        return (16 + 12 * self.channels + 4) if self.legacy else (12 + 12 * self.channels)

    @property
    def size(self) -> int:
        return self.header_size + self.columns * self.col_size + (0 if self.legacy else 32)

    @property
    def frame_id_offset(self) -> int:
        return 10 if self.legacy else 2  # LEGACY: column 0's frame id (the SDK's choice)

    def mid_offset(self, column: int) -> int:
        return self.header_size + column * self.col_size + 8

    @property
    def dtype(self) -> np.dtype:
        return _packet_dtype(self.profile, self.channels, self.columns)


@lru_cache(maxsize=64)
def layout(profile: str, channels: int, columns: int = 16) -> PacketLayout:
    if profile not in RANGE_MASK:
        raise ValueError(f"unsupported lidar profile {profile!r}")
    return PacketLayout(profile, channels, columns)


def layout_for(info: SensorInfo) -> PacketLayout:
    return layout(info.profile, info.channels, info.columns_per_packet)


@lru_cache(maxsize=64)
def _packet_dtype(profile: str, channels: int, columns: int) -> np.dtype:
    if profile == LEGACY:
        col = np.dtype([("timestamp", "<u8"), ("measurement_id", "<u2"), ("frame_id", "<u2"),
                        ("encoder", "<u4"), ("px", PIXEL, (channels,)), ("status", "<u4")])
        return np.dtype([("cols", col, (columns,))])
    col = np.dtype([("timestamp", "<u8"), ("measurement_id", "<u2"), ("status", "<u2"),
                    ("px", PIXEL, (channels,))])
    return np.dtype([
        ("packet_type", "<u2"), ("frame_id", "<u2"), ("init_sn", "u1", (8,)),
        ("alert_flags", "u1"), ("_r13", "u1", (3,)), ("countdown_thermal", "u1"),
        ("countdown_shot", "u1"), ("thermal", "u1"), ("shot", "u1"), ("_r20", "u1", (12,)),
        ("cols", col, (columns,)), ("footer", "u1", (24,)), ("crc", "<u8")])


def guess_layouts(size: int, columns: int = 16) -> list[PacketLayout]:
    """Layouts of either profile with 8..256 channels whose packets have exactly ``size`` bytes."""
    out = []
    for profile, fixed, per_col in ((LEGACY, 0, 20), (RNG19, 64, 12)):
        rest = size - fixed - columns * per_col
        if rest > 0 and rest % (12 * columns) == 0 and 8 <= rest // (12 * columns) <= 256:
            out.append(layout(profile, rest // (12 * columns), columns))
    return out


def peek(payload: bytes, lay: PacketLayout) -> tuple[int, int, int]:
    """(frame_id, first measurement_id, last measurement_id) of a packet of the right size."""
    fid = struct.unpack_from("<H", payload, lay.frame_id_offset)[0]
    first = struct.unpack_from("<H", payload, lay.mid_offset(0))[0]
    last = struct.unpack_from("<H", payload, lay.mid_offset(lay.columns - 1))[0]
    return fid, first, last


def column_timestamp(payload: bytes, lay: PacketLayout, column: int) -> int:
    return int(struct.unpack_from("<Q", payload, lay.mid_offset(column) - 8)[0])


# -- lidar packets -> staggered image -----------------------------------------------------------

@dataclass(frozen=True, eq=False)
class FrameImage:
    """The staggered image of one frame's packets (column = measurement_id).

    Images are stored column-major, (W, H), which is how packets carry them; the properties
    give the SDK's (H, W) view. Columns that were not received or not valid hold zeros.
    """

    layout: PacketLayout
    fields_t: dict[str, np.ndarray]  # name -> (W, H)
    timestamp: npt.NDArray[np.uint64]  # (W,) sensor ns per column
    status: npt.NDArray[np.uint32]  # (W,)
    received: npt.NDArray[np.bool_]  # (W,) a packet carried this column
    frame_id: npt.NDArray[np.uint32]  # per packet
    init_id: npt.NDArray[np.uint32]  # per packet (0 on LEGACY)
    prod_sn: npt.NDArray[np.uint64]
    alert_flags: npt.NDArray[np.uint8]
    thermal_shutdown: npt.NDArray[np.uint8]
    shot_limiting: npt.NDArray[np.uint8]
    bad_columns: int  # columns dropped for a measurement_id outside the frame

    @property
    def width(self) -> int:
        return int(self.timestamp.shape[0])

    def field(self, name: str) -> np.ndarray:
        """An (H, W) staggered image, as ``LidarFrame.field`` gives it."""
        return self.fields_t[name].T

    @property
    def range_mm(self) -> npt.NDArray[np.uint32]:
        return self.fields_t["range"].T

    @property
    def valid_columns(self) -> npt.NDArray[np.bool_]:
        return (self.status & 1).astype(bool)


def as_packet_array(buf: bytes | bytearray | memoryview | np.ndarray,
                    lay: PacketLayout) -> npt.NDArray[np.uint8]:
    """Concatenated packets, or an (n, size) uint8 array, as an (n, size) uint8 array."""
    if isinstance(buf, np.ndarray):
        arr = np.ascontiguousarray(buf, dtype=np.uint8)
        return arr.reshape(-1, lay.size)
    if len(buf) % lay.size:
        raise ValueError(f"buffer length {len(buf)} is not a multiple of {lay.size}")
    return np.frombuffer(buf, dtype=np.uint8).reshape(-1, lay.size)


def decode_packets(buf: bytes | bytearray | memoryview | np.ndarray, lay: PacketLayout,
                   columns_per_frame: int, fields: tuple[str, ...] = FIELDS) -> FrameImage:
    """Scatter many packets of one frame into its staggered image (later packets win)."""
    arr = as_packet_array(buf, lay)
    pk = arr.view(lay.dtype).reshape(-1)
    n, h, width = len(pk), lay.channels, columns_per_frame
    cols = pk["cols"]
    mids = cols["measurement_id"].reshape(-1).astype(np.intp)
    status = cols["status"].reshape(-1).astype(np.uint32)
    valid = (status & 1).astype(bool)
    inside = mids < width
    bad_columns = int((~inside).sum())
    keep = valid & inside
    px = cols["px"]  # (n, cols, h) structured
    raw = {
        "range": lambda: np.bitwise_and(px["word"], np.uint32(RANGE_MASK[lay.profile])),
        "reflectivity": lambda: px["reflectivity"].copy(),
        "signal": lambda: px["signal"].copy(),
        "near_ir": lambda: px["near_ir"].copy(),
        "flags": lambda: (px["word"] >> np.uint32(28 if lay.legacy else 19)).astype(np.uint8)
        & np.uint8(0x0F if lay.legacy else 0x1F),
    }
    in_order = n * lay.columns == width and keep.all() and (mids == np.arange(width)).all()
    out: dict[str, np.ndarray] = {}
    for name in fields:
        values = raw[name]().reshape(-1, h)
        if in_order:
            out[name] = values
        else:
            image = np.zeros((width, h), dtype=values.dtype)
            image[mids[keep]] = values[keep]
            out[name] = image
    ts = cols["timestamp"].reshape(-1)
    if in_order:
        timestamp, col_status = ts.copy(), status
        received = np.ones(width, dtype=bool)
    else:
        timestamp = np.zeros(width, dtype=np.uint64)
        col_status = np.zeros(width, dtype=np.uint32)
        received = np.zeros(width, dtype=bool)
        timestamp[mids[keep]] = ts[keep]
        col_status[mids[keep]] = status[keep]
        received[mids[inside]] = True
    if lay.legacy:
        zeros8 = np.zeros(n, dtype=np.uint8)
        frame_id = cols["frame_id"][:, 0].astype(np.uint32)
        init_id, prod_sn = np.zeros(n, dtype=np.uint32), np.zeros(n, dtype=np.uint64)
        alert, thermal, shot = zeros8, zeros8, zeros8
    else:
        isn = pk["init_sn"].astype(np.uint64)
        init_id = (isn[:, 0] | isn[:, 1] << np.uint64(8) | isn[:, 2] << np.uint64(16)
                   ).astype(np.uint32)
        prod_sn = np.zeros(n, dtype=np.uint64)
        for k in range(5):
            prod_sn |= isn[:, 3 + k] << np.uint64(8 * k)
        frame_id = pk["frame_id"].astype(np.uint32)
        alert = pk["alert_flags"].copy()
        thermal, shot = pk["thermal"] & np.uint8(0x0F), pk["shot"] & np.uint8(0x0F)
    return FrameImage(lay, out, timestamp, col_status, received, frame_id, init_id, prod_sn,
                      alert, thermal, shot, bad_columns)


def destagger(info: SensorInfo, staggered: np.ndarray) -> np.ndarray:
    """(H, W) staggered image -> the image as seen: out[row, (col + shift[row]) % W] = in."""
    h, w = staggered.shape[:2]
    cols = (np.arange(w)[None, :] - info.pixel_shift_by_row[:h, None]) % w
    return np.take_along_axis(staggered, cols.reshape(h, w, *([1] * (staggered.ndim - 2))),
                              axis=1)


# -- XYZ ----------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class XyzLut:
    """Per staggered pixel (index col * H + row): P = range_mm * direction + offset.

    The direction already carries the mm -> m scale; both are in the sensor FRD frame.
    """

    direction: npt.NDArray[np.float32]  # (W * H, 3), C order
    offset: npt.NDArray[np.float32]  # (W * H, 3)
    width: int
    height: int

    @property
    def direction_flat(self) -> npt.NDArray[np.float32]:
        return self.direction.reshape(-1)

    @property
    def offset_flat(self) -> npt.NDArray[np.float32]:
        return self.offset.reshape(-1)

    @property
    def channel_of_pixel(self) -> npt.NDArray[np.uint16]:
        return _channels(self.width, self.height)


@lru_cache(maxsize=16)
def _channels(width: int, height: int) -> npt.NDArray[np.uint16]:
    return np.tile(np.arange(height, dtype=np.uint16), width)


def xyz_lut_native(info: SensorInfo) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """ouster-sdk's ``make_xyz_lut`` in float64, sensor frame, (W, H, 3) each."""
    w = info.columns_per_frame
    theta_e = 2 * np.pi - np.arange(w) * (2 * np.pi / w)  # encoder angle per column
    theta_a = -np.deg2rad(info.beam_azimuth_deg)
    phi = np.deg2rad(info.beam_altitude_deg)
    b = info.beam_to_lidar
    n = b[0, 3]
    n_e = n if b[2, 3] == 0 else float(np.hypot(b[0, 3], b[2, 3]))
    angle = theta_e[:, None] + theta_a[None, :]
    cos_phi = np.cos(phi)[None, :]
    d = np.stack([np.cos(angle) * cos_phi, np.sin(angle) * cos_phi,
                  np.broadcast_to(np.sin(phi)[None, :], angle.shape)], axis=-1)
    o = np.stack([np.cos(theta_e)[:, None] * n - d[..., 0] * n_e,
                  np.sin(theta_e)[:, None] * n - d[..., 1] * n_e,
                  -d[..., 2] * n_e + b[2, 3]], axis=-1)
    rot, trans = info.lidar_to_sensor[:3, :3], info.lidar_to_sensor[:3, 3]
    return (d @ rot.T) * 0.001, (o @ rot.T + trans) * 0.001


_FRD = np.array([1.0, -1.0, -1.0])


@lru_cache(maxsize=8)
def make_xyz_lut(info: SensorInfo) -> XyzLut:
    """The float32 FRD table of ``info`` (cached per SensorInfo object)."""
    d, o = xyz_lut_native(info)
    w, h = info.columns_per_frame, info.channels
    return XyzLut(np.ascontiguousarray((d * _FRD).reshape(-1, 3), dtype=np.float32),
                  np.ascontiguousarray((o * _FRD).reshape(-1, 3), dtype=np.float32), w, h)


def xyz_image(image: FrameImage, lut: XyzLut) -> npt.NDArray[np.float32]:
    """(H, W, 3) FRD metres for every pixel, zeros where there is no return (as the SDK)."""
    r = image.fields_t["range"].reshape(-1).astype(np.float32)
    xyz = lut.direction * r[:, None] + lut.offset
    xyz[r == 0] = 0
    return xyz.reshape(lut.width, lut.height, 3).transpose(1, 0, 2)


@dataclass(frozen=True, eq=False)
class Points:
    """The returns of one frame image."""

    xyz: npt.NDArray[np.float32]  # (M, 3) FRD metres
    t_sensor_ns: npt.NDArray[np.int64]  # (M,) the column timestamps, sensor clock
    reflectivity: npt.NDArray[np.uint8]
    channel: npt.NDArray[np.uint16]  # beam (row) index
    per_column: npt.NDArray[np.intp]  # (W,) points in each staggered column

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def column(self) -> npt.NDArray[np.intp]:
        """The staggered column (measurement_id) of each point."""
        return np.repeat(np.arange(len(self.per_column)), self.per_column)


def frame_points(image: FrameImage, lut: XyzLut, min_range_mm: int = 1,
                 max_range_mm: int = 0xFFFFFFFF, *, compiled: bool | None = None) -> Points:
    """Every pixel with min_range_mm <= range <= max_range_mm (and never a zero range).

    Runs the compiled kernel (:mod:`drivers.ouster.kernels`) when numba is installed, else
    (or with ``compiled=False``) :func:`frame_points_numpy`, its reference: the same arrays.
    """
    if compiled is None:
        compiled = kernels.AVAILABLE
    if not compiled:
        return frame_points_numpy(image, lut, min_range_mm, max_range_mm)
    got = np.flatnonzero(image.received)
    c0, c1 = (int(got[0]), int(got[-1]) + 1) if len(got) else (0, 0)
    lo, hi = max(min_range_mm, 1), min(max_range_mm, 0xFFFFFFFF)
    xyz, t, refl, channel, per_column = kernels.frame_points_kernel(
        image.fields_t["range"], image.fields_t.get("reflectivity"), image.timestamp, c0, c1,
        lo, hi, lut.direction, lut.offset)
    return Points(xyz, t, refl, channel, per_column)


def frame_points_numpy(image: FrameImage, lut: XyzLut, min_range_mm: int = 1,
                       max_range_mm: int = 0xFFFFFFFF) -> Points:
    """:func:`frame_points` in pure numpy (the fallback and the kernel's test oracle).

    Points come column by column (staggered order). XYZ is computed over the span of columns
    that arrived (all of a full frame, a slice of a partial or azimuth-windowed one) in flat
    contiguous passes, then the valid rows are gathered once: on numpy, per-axis work on an
    (M, 3) array costs more than computing the pixels that are then dropped.
    """
    h, w = lut.height, lut.width
    got = np.flatnonzero(image.received)
    c0, c1 = (int(got[0]), int(got[-1]) + 1) if len(got) else (0, 0)
    rng = image.fields_t["range"][c0:c1].reshape(-1)
    keep = rng >= max(min_range_mm, 1)
    if max_range_mm < RANGE_MASK[LEGACY]:
        keep &= rng <= max_range_mm
    idx = np.flatnonzero(keep)
    per_column = np.zeros(w, dtype=np.intp)
    per_column[c0:c1] = np.diff(np.searchsorted(idx, np.arange(0, (c1 - c0) * h + 1, h)))
    r3 = np.repeat(rng.astype(np.float32), 3)
    r3 *= lut.direction_flat[c0 * h * 3:c1 * h * 3]
    r3 += lut.offset_flat[c0 * h * 3:c1 * h * 3]
    xyz = np.take(r3.view(_ROW), idx).view(np.float32).reshape(-1, 3)
    t = np.repeat(image.timestamp.astype(np.int64), per_column)
    refl = image.fields_t.get("reflectivity")
    reflectivity = (np.take(refl[c0:c1].reshape(-1), idx) if refl is not None
                    else np.zeros(len(idx), dtype=np.uint8))
    channel = np.take(lut.channel_of_pixel[c0 * h:c1 * h], idx)
    return Points(xyz, t, reflectivity, channel, per_column)


_ROW = np.dtype("V12")  # one xyz row of float32, moved as a unit


# -- IMU ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ImuSample:
    """One IMU measurement in the sensor FRD frame, SI units.

    ``t_ns`` is the gyro time on the common scale once the driver has judged the sensor clock
    (the raw sensor time before that); the three raw stamps stay as the sensor sent them.
    """

    t_ns: int
    accel_mps2: tuple[float, float, float]  # specific force (about (0, 0, -9.81) upright)
    gyro_rps: tuple[float, float, float]  # angular rate about x (roll), y (pitch), z (yaw)
    sys_ns: int
    accel_ns: int
    gyro_ns: int


IMU_LEGACY_SIZE = 48
_IMU_LEGACY = struct.Struct("<QQQ6f")
_IMU_MEAS = np.dtype([("timestamp", "<u8"), ("measurement_id", "<u2"), ("status", "<u2"),
                      ("accel", "<f4", (3,)), ("gyro", "<f4", (3,))])
assert _IMU_MEAS.itemsize == 36


def imu_packet_size(profile: str, measurements: int) -> int:
    return IMU_LEGACY_SIZE if profile != IMU_NMEA else 32 + 100 + 36 * measurements + 32


def _to_frd(imu_to_sensor: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (v @ imu_to_sensor[:3, :3].T) * _FRD


def decode_imu(payload: bytes, info: SensorInfo) -> list[ImuSample] | None:
    """The samples of one IMU packet, or None when it is not a valid packet of this sensor.

    LEGACY: one sample (g, deg/s). ACCEL32_GYRO32_NMEA (fw 3.2+, less verified): the 32-byte
    packet header, a 100-byte NMEA block, then ``imu_measurements_per_packet`` 36-byte
    measurements, each with its own status bit 0 = valid.
    """
    if len(payload) != imu_packet_size(info.imu_profile, info.imu_measurements_per_packet):
        return None
    if info.imu_profile != IMU_NMEA:
        sys_ns, accel_ns, gyro_ns, *vals = _IMU_LEGACY.unpack(payload)
        v = np.array([vals[:3], vals[3:]], dtype=np.float64)
        if not np.isfinite(v).all():
            return None
        acc, gyr = _to_frd(info.imu_to_sensor, v) * [[G], [np.pi / 180]]
        return [ImuSample(gyro_ns, tuple(acc.tolist()), tuple(gyr.tolist()),  # type: ignore[arg-type]
                          sys_ns, accel_ns, gyro_ns)]
    meas = np.frombuffer(payload, dtype=_IMU_MEAS, count=info.imu_measurements_per_packet,
                         offset=132)
    meas = meas[(meas["status"] & 1).astype(bool)]
    acc = _to_frd(info.imu_to_sensor, meas["accel"].astype(np.float64)) * G
    gyr = _to_frd(info.imu_to_sensor, meas["gyro"].astype(np.float64)) * (np.pi / 180)
    ok = np.isfinite(acc).all(axis=1) & np.isfinite(gyr).all(axis=1)
    return [ImuSample(int(t), tuple(a), tuple(g), int(t), int(t), int(t))  # type: ignore[arg-type]
            for t, a, g in zip(meas["timestamp"][ok].tolist(), acc[ok].tolist(),
                               gyr[ok].tolist(), strict=True)]
