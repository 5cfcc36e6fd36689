"""Ouster packet encoding for the simulator: CRC-64/XZ and the lidar and IMU packet layouts
(lidar-formats.md section 1), vectorised over whole frames."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from simulators.ouster_http import COLUMNS_PER_PACKET, RNG19

PLACEHOLDER_FOOTER = 0xDEADBEEF0000C0DE  # fw 2.x: no CRC (the v2.3.0 sample)
ENCODER_TICKS = 90112
MAX_RANGE_MM = {"LEGACY": (1 << 20) - 1, RNG19: (1 << 19) - 1}


# --- CRC-64/XZ ---------------------------------------------------------------------------------

def _crc_table() -> np.ndarray:
    t = np.arange(256, dtype=np.uint64)
    for _ in range(8):
        t = np.where(t & np.uint64(1), (t >> np.uint64(1)) ^ np.uint64(0xC96C5795D7870F42),
                     t >> np.uint64(1))
    return t


_CRC_TABLE = _crc_table()
_CRC_LIST = [int(v) for v in _CRC_TABLE]
_FF, _8 = np.uint64(0xFF), np.uint64(8)


def crc64_xz(data: bytes) -> int:
    """CRC-64/XZ of one buffer (byte at a time; for small data and reference)."""
    crc = 0xFFFF_FFFF_FFFF_FFFF
    for b in data:
        crc = _CRC_LIST[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFF_FFFF_FFFF_FFFF


class Crc64Rows:
    """CRC-64/XZ of every row of an (n, size) uint8 array at numpy speed.

    The CRC register is linear: each row is cut into K chunks whose registers (from zero)
    are computed side by side, then each is carried over the zeros after it by a precomputed
    "advance by m zero bytes" operator (8 byte-indexed tables) and the results XORed; the
    init/xorout part is the CRC of ``size`` zero bytes.
    """

    def __init__(self, size: int, chunks: int = 128) -> None:
        self.size, self.k = size, chunks
        self.ln = -(-size // chunks)
        basis = (np.arange(256, dtype=np.uint64)[None, :]
                 << (_8 * np.arange(8, dtype=np.uint64))[:, None])
        step = basis.copy()
        for _ in range(self.ln):
            step = _CRC_TABLE[(step & _FF).astype(np.intp)] ^ (step >> _8)
        ops = np.empty((chunks, 8, 256), dtype=np.uint64)
        ops[-1] = basis
        for c in range(chunks - 2, -1, -1):
            ops[c] = self._apply(step, ops[c + 1])
        self.ops = ops
        self.const = np.uint64(crc64_xz(bytes(size)))

    @staticmethod
    def _apply(op: np.ndarray, x: np.ndarray) -> np.ndarray:
        out = np.zeros(x.shape, dtype=np.uint64)
        for j in range(8):
            out ^= op[j][((x >> np.uint64(8 * j)) & _FF).astype(np.intp)]
        return out

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        n = rows.shape[0]
        padded = np.zeros((n, self.k * self.ln), dtype=np.uint8)
        padded[:, padded.shape[1] - self.size:] = rows  # leading zeros leave a zero register
        cols = np.ascontiguousarray(padded.reshape(n, self.k, self.ln).transpose(2, 0, 1))
        reg = np.zeros((n, self.k), dtype=np.uint64)
        for byte in cols:
            reg = _CRC_TABLE[(reg & _FF).astype(np.uint8) ^ byte] ^ (reg >> _8)
        out = np.zeros_like(reg)
        kk = np.arange(self.k)[None, :]
        for j in range(8):
            out ^= self.ops[kk, j, ((reg >> np.uint64(8 * j)) & _FF).astype(np.intp)]
        return np.bitwise_xor.reduce(out, axis=1) ^ self.const


@lru_cache(maxsize=8)
def crc_rows(size: int) -> Crc64Rows:
    return Crc64Rows(size)


# --- packets -----------------------------------------------------------------------------------

@lru_cache(maxsize=16)
def packet_dtype(profile: str, h: int) -> np.dtype:
    """One lidar packet (16 columns of ``h`` channels) as a numpy structured type."""
    if profile == "LEGACY":
        ch = np.dtype([("range", "<u4"), ("refl", "u1"), ("r0", "u1"), ("signal", "<u2"),
                       ("nir", "<u2"), ("r1", "<u2")])
        col = np.dtype([("ts", "<u8"), ("mid", "<u2"), ("fid", "<u2"), ("enc", "<u4"),
                        ("ch", ch, (h,)), ("status", "<u4")])
        return np.dtype([("cols", col, (COLUMNS_PER_PACKET,))])
    ch = np.dtype([("range", "<u4"), ("refl", "u1"), ("r0", "u1"), ("signal", "<u2"),
                   ("nir", "<u2"), ("r1", "u1"), ("window", "u1")])
    col = np.dtype([("ts", "<u8"), ("mid", "<u2"), ("status", "<u2"), ("ch", ch, (h,))])
    head = np.dtype([("type", "<u2"), ("fid", "<u2"), ("init_id", "u1", (3,)),
                     ("sn", "u1", (5,)), ("alert", "u1"), ("r0", "u1", (3,)),
                     ("cd_thermal", "u1"), ("cd_shot", "u1"), ("thermal", "u1"),
                     ("shot", "u1"), ("r1", "u1", (12,))])
    return np.dtype([("head", head), ("cols", col, (COLUMNS_PER_PACKET,)),
                     ("foot", "u1", (24,)), ("crc", "<u8")])


def encode_lidar(profile: str, ts: np.ndarray, frame_id: int, range_mm: np.ndarray,
                 refl: np.ndarray, signal: np.ndarray, nir: np.ndarray, *, w_frame: int,
                 first_col: int = 0, init_id: int = 0, prod_sn: int = 0,
                 fw_major: int = 3) -> np.ndarray:
    """Columns ``first_col..`` of a frame as (n, size) uint8 packets (``bytes(row)`` is one
    UDP payload). ``ts`` (n*16,) sensor ns; the pixel arrays (n*16, h), range in mm."""
    nc, h = np.shape(range_mm)
    n = nc // COLUMNS_PER_PACKET
    p = np.zeros(n, dtype=packet_dtype(profile, h))
    cols = p["cols"]  # (n, 16): a view (a reshape would copy where there is a header)
    mid = (first_col + np.arange(nc)).reshape(n, COLUMNS_PER_PACKET)
    cols["ts"], cols["mid"] = np.reshape(ts, mid.shape), mid
    ch = cols["ch"]
    ch["range"] = np.minimum(range_mm, MAX_RANGE_MM[profile]).reshape(n, -1, h)
    for name, v in (("refl", refl), ("signal", signal), ("nir", nir)):
        ch[name] = np.reshape(v, (n, -1, h))
    if profile == "LEGACY":
        cols["fid"], cols["enc"] = frame_id & 0xFFFF, mid * (ENCODER_TICKS // w_frame)
        cols["status"] = 0xFFFFFFFF
        return p.view(np.uint8).reshape(len(p), -1)
    cols["status"] = 1
    ch["window"] = 0xFF if fw_major >= 3 else 0  # what the v3.2 / v2.3.0 samples hold
    hd = p["head"]
    hd["type"], hd["fid"] = 1, frame_id & 0xFFFF
    hd["init_id"] = np.frombuffer(int(init_id).to_bytes(3, "little"), np.uint8)
    hd["sn"] = np.frombuffer(int(prod_sn).to_bytes(5, "little"), np.uint8)
    out = p.view(np.uint8).reshape(len(p), -1)
    if fw_major >= 3:
        p["crc"] = crc_rows(out.shape[1] - 8)(out[:, :-8])
    else:
        p["crc"] = PLACEHOLDER_FOOTER
    return out


IMU_DTYPE = np.dtype([("sys_ts", "<u8"), ("accel_ts", "<u8"), ("gyro_ts", "<u8"),
                      ("accel", "<f4", (3,)), ("gyro", "<f4", (3,))])
assert IMU_DTYPE.itemsize == 48


def encode_imu(sys_ts: np.ndarray, accel_ts: np.ndarray, gyro_ts: np.ndarray,
               accel_g: np.ndarray, gyro_dps: np.ndarray) -> np.ndarray:
    """LEGACY IMU packets, (m, 48) uint8: accel in g, angular rate in deg/s."""
    p = np.zeros(len(sys_ts), dtype=IMU_DTYPE)
    p["sys_ts"], p["accel_ts"], p["gyro_ts"] = sys_ts, accel_ts, gyro_ts
    p["accel"], p["gyro"] = accel_g, gyro_dps
    return p.view(np.uint8).reshape(len(p), 48)
