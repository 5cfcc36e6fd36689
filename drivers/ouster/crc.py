"""CRC-64/XZ of Ouster fw 3.x lidar packets, vectorised.

The CRC (ECMA-182 polynomial, reflected, init and xorout all ones; ``parsing.cpp: crc64_compute``)
covers everything but the last 8 bytes of a non-legacy packet, which hold it as a LE u64.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

# Linear over GF(2), so the raw CRC of a message is the XOR of one table entry per byte:
# position r of a 256-byte block has its own table (the byte's CRC pushed through the zero
# bytes after it), then one table per block pushes each block's CRC to the end of the message.
# That is two gathers per byte in numpy instead of a Python loop (about 50 us per 24 KB packet).

_POLY = 0xC96C5795D7870F42
_ALL = 0xFFFFFFFFFFFFFFFF
_BLOCK = 256


def _sarwate_table() -> npt.NDArray[np.uint64]:
    table = np.zeros(256, dtype=np.uint64)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ (_POLY if c & 1 else 0)
        table[i] = c
    return table


_TABLE = _sarwate_table()


def _zero_bytes(x: npt.NDArray[np.uint64], n: int) -> npt.NDArray[np.uint64]:
    """The CRC register after ``n`` zero bytes, for many registers at once."""
    for _ in range(n):
        x = _TABLE[(x & np.uint64(0xFF)).astype(np.intp)] ^ (x >> np.uint64(8))
    return x


def _apply(tab: npt.NDArray[np.uint64], x: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    """A linear map on 64-bit registers given as 8 byte tables (8, 256)."""
    out = np.zeros_like(x)
    for k in range(8):
        out ^= tab[k][((x >> np.uint64(8 * k)) & np.uint64(0xFF)).astype(np.intp)]
    return out


@lru_cache(maxsize=1)
def _crc_tables() -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.uint64],
                           npt.NDArray[np.uint64]]:
    pos = np.empty((_BLOCK, 256), dtype=np.uint64)
    pos[-1] = _TABLE
    for r in range(_BLOCK - 2, -1, -1):
        pos[r] = _zero_bytes(pos[r + 1], 1)
    unit = np.arange(256, dtype=np.uint64)[None, :] << (
        np.uint64(8) * np.arange(8, dtype=np.uint64)[:, None])  # (8, 256): byte k = v
    return pos.reshape(-1), unit, _zero_bytes(unit.copy(), _BLOCK)


@lru_cache(maxsize=16)
def _crc_plan(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp],
                               npt.NDArray[np.uint64], npt.NDArray[np.intp], np.uint64]:
    _, unit, shift_block = _crc_tables()
    blocks = -(-n // _BLOCK)
    pad = blocks * _BLOCK - n  # as if the message had leading zeros (no effect from init 0)
    pos_off = (((np.arange(n) + pad) % _BLOCK) * 256).astype(np.intp)
    starts = np.r_[0, np.arange(1, blocks) * _BLOCK - pad].astype(np.intp)
    shifts = np.empty((blocks, 8, 256), dtype=np.uint64)
    shifts[0] = unit
    for j in range(1, blocks):
        shifts[j] = _apply(shift_block, shifts[j - 1])
    byte_off = (np.arange(blocks * 8) * 256).astype(np.intp)
    init = int(_zero_bytes(np.array([_ALL], dtype=np.uint64), n)[0])
    return pos_off, starts, shifts[::-1].reshape(-1), byte_off, np.uint64(init ^ _ALL)


def crc64_xz_many(data: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint64]:
    """CRC-64/XZ of each row of an (n, L) uint8 array."""
    data = np.ascontiguousarray(data, dtype=np.uint8)
    if data.ndim != 2:
        raise ValueError("expected an (n, L) uint8 array")
    n, length = data.shape
    if length == 0:
        return np.zeros(n, dtype=np.uint64)
    pos_table = _crc_tables()[0]
    pos_off, starts, shifts, byte_off, final = _crc_plan(length)
    per_byte = np.take(pos_table, data + pos_off)
    per_block = np.bitwise_xor.reduceat(per_byte, starts, axis=1)
    moved = np.take(shifts, per_block.astype("<u8").view(np.uint8) + byte_off)
    return np.bitwise_xor.reduce(moved, axis=1) ^ final


def crc64_xz(data: bytes | bytearray | memoryview) -> int:
    """CRC-64/XZ (ECMA-182 reflected, init and xorout all ones) of a byte string."""
    return int(crc64_xz_many(np.frombuffer(data, dtype=np.uint8)[None, :])[0])


def packet_crc_ok(payload: bytes) -> bool:
    """Whether a non-legacy packet's last 8 bytes hold the CRC-64 of everything before them."""
    return len(payload) > 8 and crc64_xz(memoryview(payload)[:-8]) == int.from_bytes(
        payload[-8:], "little")


FW2_PLACEHOLDER_CRC = 0xDEADBEEF0000C0DE  # what fw 2.x writes where fw 3.x puts the CRC
