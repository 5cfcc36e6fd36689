"""Optional compiled kernel for the XT32 packets -> points step (numba, the ``fast`` extra).

:func:`drivers.hesai_xt32.protocol.decode_packets_numpy` is the reference and the fallback:
this kernel gives the same arrays (the same float32 and complex64 operations in the same
order, no fast-math) in two passes over the packet bytes instead of some thirty numpy passes
and their temporaries. It covers the default decode (no firetime correction, no dual-return
distance threshold); other settings run the numpy path. Used when numba imports and
``EDGE_NUMBA`` is not ``0``; numba ships wheels for x86-64 and aarch64 (Jetson).
``bench/bench_xt32_decode.py`` measures both.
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

_UNITS_AT = 14  # byte offset of block 0's first unit: 12-byte header + 2-byte azimuth
_BLOCK_BYTES = 130


def _xt32_kernel(b8: Any, lo: Any, hi: Any, scale: Any, dual: Any, az: Any, block_time: Any,
                 return_id_of_block: Any, block_turn: Any, near_row: Any, near_turns: Any,
                 selected: int, use_selected: bool, unit_circle: Any, horizontal: Any,
                 sin_el: Any, frd: bool) -> Any:
    """(xyz, t_ns, reflectivity, channel, return_id, turn) of the kept returns."""
    n = b8.shape[0]
    keep = np.zeros(n * 256, dtype=np.bool_)
    m = 0
    for p in range(n):
        lo_p, hi_p, dual_p = lo[p], hi[p], dual[p]
        for b in range(8):
            blk = p * 8 + b
            row = near_row[blk]
            at = _UNITS_AT + b * _BLOCK_BYTES
            for c in range(32):
                o = at + 4 * c
                raw = np.int64(b8[p, o]) | (np.int64(b8[p, o + 1]) << 8)
                if raw < lo_p or raw > hi_p:
                    continue
                if dual_p and (b & 1) == 0:  # both returns alike: keep the later one only
                    q = o + _BLOCK_BYTES
                    if (b8[p, o] == b8[p, q] and b8[p, o + 1] == b8[p, q + 1]
                            and b8[p, o + 2] == b8[p, q + 2]):
                        continue
                if use_selected:
                    turn = near_turns[row, c] if row >= 0 else block_turn[blk]
                    if turn != selected:
                        continue
                keep[blk * 32 + c] = True
                m += 1
    xyz = np.empty((m, 3), dtype=np.float32)
    t_ns = np.empty(m, dtype=np.int64)
    reflectivity = np.empty(m, dtype=np.uint8)
    channel = np.empty(m, dtype=np.uint16)
    return_id = np.empty(m, dtype=np.uint8)
    turns = np.empty(m, dtype=np.int32)
    right, fwd = (1, 0) if frd else (0, 1)
    i = 0
    for p in range(n):
        s = scale[p]
        for b in range(8):
            blk = p * 8 + b
            base = blk * 32
            row = near_row[blk]
            at = _UNITS_AT + b * _BLOCK_BYTES
            e = unit_circle[az[blk]]
            er, ei = e.real, e.imag
            tb = block_time[blk]
            rid = return_id_of_block[blk]
            bt = block_turn[blk]
            for c in range(32):
                if not keep[base + c]:
                    continue
                o = at + 4 * c
                raw = np.uint32(b8[p, o]) | (np.uint32(b8[p, o + 1]) << np.uint32(8))
                d = np.float32(raw) * s
                # numpy's complex64 product rounds like fma(a, b, c): products of float32
                # are exact in float64, so one float64 sum then float32 gives the same.
                hc = horizontal[c]
                re = np.float32(np.float64(er) * np.float64(hc.real)
                                - np.float64(np.float32(ei * hc.imag)))
                im = np.float32(np.float64(er) * np.float64(hc.imag)
                                + np.float64(np.float32(ei * hc.real)))
                xyz[i, right] = im * d
                xyz[i, fwd] = re * d
                z = sin_el[c] * d
                xyz[i, 2] = -z if frd else z
                t_ns[i] = tb + c * 1512
                reflectivity[i] = b8[p, o + 2]
                channel[i] = c
                return_id[i] = rid
                turns[i] = near_turns[row, c] if row >= 0 else bt
                i += 1
    return xyz, t_ns, reflectivity, channel, return_id, turns


_xt32_jit = None if numba is None else numba.njit(cache=True, nogil=True)(_xt32_kernel)


def decode_kernel(b8: npt.NDArray[np.uint8], lo: npt.NDArray[np.int64],
                  hi: npt.NDArray[np.int64], scale: npt.NDArray[np.float32],
                  dual: npt.NDArray[np.bool_], az: npt.NDArray[np.intp],
                  block_time: npt.NDArray[np.int64], return_id_of_block: npt.NDArray[np.uint8],
                  block_turn: npt.NDArray[np.int32], near_row: npt.NDArray[np.int32],
                  near_turns: npt.NDArray[np.int32], selected: int | None,
                  unit_circle: npt.NDArray[np.complex64], horizontal: npt.NDArray[np.complex64],
                  sin_el: npt.NDArray[np.float32], frd: bool) -> tuple[np.ndarray, ...]:
    """Run the compiled kernel on validated (n, 1080) packets (check :data:`AVAILABLE`)."""
    assert _xt32_jit is not None
    return _xt32_jit(  # type: ignore[no-any-return]
        np.ascontiguousarray(b8), lo, hi, scale, dual, az, block_time, return_id_of_block,
        block_turn, near_row, np.ascontiguousarray(near_turns, dtype=np.int32),
        0 if selected is None else int(selected), selected is not None, unit_circle,
        horizontal, sin_el, frd)
