"""Optional compiled kernel for the Ouster frame -> points step (numba, the ``fast`` extra).

The pure-numpy :func:`drivers.ouster.protocol.frame_points_numpy` is the reference and the
fallback: this kernel gives the same arrays bit for bit (same float32 operations in the same
order, no fast-math), in one pass over the image instead of a dozen numpy passes and their
temporaries. It is used when numba imports and ``EDGE_NUMBA`` is not ``0``; numba ships wheels
for x86-64 and aarch64 (Jetson). ``bench/bench_ouster_decode.py`` measures both.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import numpy.typing as npt

try:  # pragma: no cover - exercised when the extra is installed
    if os.environ.get("EDGE_NUMBA", "1") == "0":
        raise ImportError("disabled by EDGE_NUMBA=0")
    import numba
except ImportError:  # the numpy path runs instead
    numba = None  # type: ignore[assignment]

AVAILABLE = numba is not None


def _points_kernel(rng: Any, refl: Any, has_refl: bool, timestamp: Any, c0: int, c1: int,
                   lo: int, hi: int, direction: Any, offset: Any) -> Any:
    """(xyz, t, reflectivity, channel, per_column) for pixels with lo <= range <= hi."""
    w, h = rng.shape
    per_column = np.zeros(w, dtype=np.intp)
    m = 0
    for c in range(c0, c1):
        k = 0
        for r in range(h):
            v = rng[c, r]
            if v >= lo and v <= hi:
                k += 1
        per_column[c] = k
        m += k
    xyz = np.empty((m, 3), dtype=np.float32)
    t = np.empty(m, dtype=np.int64)
    reflectivity = np.zeros(m, dtype=np.uint8)
    channel = np.empty(m, dtype=np.uint16)
    i = 0
    for c in range(c0, c1):
        if per_column[c] == 0:
            continue
        tc = np.int64(timestamp[c])
        base = c * h
        for r in range(h):
            v = rng[c, r]
            if v >= lo and v <= hi:
                f = np.float32(v)
                p = base + r
                xyz[i, 0] = f * direction[p, 0] + offset[p, 0]
                xyz[i, 1] = f * direction[p, 1] + offset[p, 1]
                xyz[i, 2] = f * direction[p, 2] + offset[p, 2]
                t[i] = tc
                if has_refl:
                    reflectivity[i] = refl[c, r]
                channel[i] = r
                i += 1
    return xyz, t, reflectivity, channel, per_column


_points_jit = None if numba is None else numba.njit(cache=True, nogil=True)(_points_kernel)


def frame_points_kernel(rng: npt.NDArray[np.uint32], refl: npt.NDArray[np.uint8] | None,
                        timestamp: npt.NDArray[np.uint64], c0: int, c1: int, lo: int, hi: int,
                        direction: npt.NDArray[np.float32], offset: npt.NDArray[np.float32]
                        ) -> tuple[np.ndarray, ...]:
    """Run the compiled kernel (numba must be available: check :data:`AVAILABLE`)."""
    assert _points_jit is not None
    has_refl = refl is not None
    refl_arr = np.ascontiguousarray(refl) if refl is not None else np.zeros((1, 1), np.uint8)
    return _points_jit(np.ascontiguousarray(rng), refl_arr, has_refl,  # type: ignore[no-any-return]
                       np.ascontiguousarray(timestamp), c0, c1, lo, hi, direction, offset)


def _packets_kernel(words: Any, cpp: int, header_w: int, col_w: int, px_w: int, status_w: int,
                    height: int, width: int, mask: int, lo: int, hi: int, direction: Any,
                    offset: Any, offset_ns: int) -> Any:
    """Packets (as u32 words) -> (xyz, t + offset_ns, intensity f32, channel, per_column).

    What ``decode_packets`` + ``frame_points_numpy`` + the assembler's conversions give, read
    straight from the packet bytes: a column is taken from the last packet that carries its
    measurement id with the valid bit set (``status_w`` < 0: the RNG19 u16 status beside the
    measurement id; else the LEGACY u32 status word at that offset in the column).
    """
    n = words.shape[0]
    src = np.full(width, -1, dtype=np.int64)  # word offset (packet * row + column) per column
    row = words.shape[1]
    for p in range(n):
        for j in range(cpp):
            at = header_w + j * col_w
            head = words[p, at + 2]
            mid = head & 0xFFFF
            status = (head >> 16) if status_w < 0 else words[p, at + status_w]
            if status & 1 and mid < width:
                src[mid] = p * row + at
    flat = words.reshape(-1)
    per_column = np.zeros(width, dtype=np.intp)
    m = 0
    for c in range(width):
        s = src[c]
        if s < 0:
            continue
        k = 0
        for r in range(height):
            v = flat[s + px_w + 3 * r] & mask
            if v >= lo and v <= hi:
                k += 1
        per_column[c] = k
        m += k
    xyz = np.empty((m, 3), dtype=np.float32)
    t = np.empty(m, dtype=np.int64)
    intensity = np.empty(m, dtype=np.float32)
    channel = np.empty(m, dtype=np.uint16)
    i = 0
    for c in range(width):
        s = src[c]
        if s < 0 or per_column[c] == 0:
            continue
        tc = np.int64(np.uint64(flat[s]) | (np.uint64(flat[s + 1]) << np.uint64(32)))
        tc += offset_ns
        base = c * height
        for r in range(height):
            at = s + px_w + 3 * r
            v = flat[at] & mask
            if v >= lo and v <= hi:
                f = np.float32(v)
                q = base + r
                xyz[i, 0] = f * direction[q, 0] + offset[q, 0]
                xyz[i, 1] = f * direction[q, 1] + offset[q, 1]
                xyz[i, 2] = f * direction[q, 2] + offset[q, 2]
                t[i] = tc
                intensity[i] = np.float32(flat[at + 1] & 0xFF)
                channel[i] = r
                i += 1
    return xyz, t, intensity, channel, per_column


_packets_jit = None if numba is None else numba.njit(cache=True, nogil=True)(_packets_kernel)


def packets_cloud_kernel(rows: npt.NDArray[np.uint8], legacy: bool, channels: int, cpp: int,
                         width: int, mask: int, lo: int, hi: int,
                         direction: npt.NDArray[np.float32], offset: npt.NDArray[np.float32],
                         offset_ns: int) -> tuple[np.ndarray, ...]:
    """A frame's (n, size) packet rows -> the arrays of its PointCloud, in one compiled pass.

    Every offset in both profiles is a multiple of 4 bytes (LEGACY columns are 20 + 12 H
    bytes, RNG19 ones 12 + 12 H after a 32-byte header), so the packets are read as u32 words.
    """
    assert _packets_jit is not None
    words = np.ascontiguousarray(rows).view("<u4")
    header_w = 0 if legacy else 8
    col_w = (20 + 12 * channels) // 4 if legacy else (12 + 12 * channels) // 4
    px_w = 4 if legacy else 3
    status_w = 4 + 3 * channels if legacy else -1
    return _packets_jit(words, cpp, header_w, col_w, px_w, status_w,  # type: ignore[no-any-return]
                        channels, width, mask, lo, hi, direction, offset, offset_ns)
