"""Stereo pairs from two camera streams by time stamp. I/O-free.

``pair_times`` matches two sorted time arrays: a left and a right time pair when each is the
other's nearest and they lie within ``max_skew``, which holds up against jitter, a frame lost
on one side and neighbours of the same stream competing for one partner. ``StereoPairer``
does the same online: frames wait in a small per-side buffer until their partner arrives
(in any order) and are given up as unpaired once the other side has moved on by more than
``max_skew + hold`` or the buffer is full. Constant clock offsets between the two cameras are
removed by the caller before frames come here (``right_offset_ms``).
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

import numpy as np
import numpy.typing as npt

Side = Literal["left", "right"]
T = TypeVar("T")
MIN_HOLD_NS = 100_000_000  # an unpaired frame waits at least this long for a late partner
DEPTH = 16  # frames held per side at most


def _nearest(ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into sorted ``ref`` of the element nearest each ``t`` (the earlier on a tie)."""
    j = np.searchsorted(ref, t)
    lo = np.clip(j - 1, 0, len(ref) - 1)
    hi = np.clip(j, 0, len(ref) - 1)
    return np.where(np.abs(t - ref[lo]) <= np.abs(ref[hi] - t), lo, hi)


def pair_times(left: npt.ArrayLike, right: npt.ArrayLike, max_skew_ns: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(il, ir)`` of mutually nearest left/right times within ``max_skew_ns``.

    Both inputs must be sorted ascending (int64 ns); the result is in ascending time order.
    """
    a = np.asarray(left, dtype=np.int64)
    b = np.asarray(right, dtype=np.int64)
    if len(a) == 0 or len(b) == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    nb = _nearest(b, a)  # each left's nearest right
    na = _nearest(a, b)  # each right's nearest left
    il = np.flatnonzero((na[nb] == np.arange(len(a))) & (np.abs(a - b[nb]) <= max_skew_ns))
    return il, nb[il]


@dataclass(frozen=True)
class Stamped(Generic[T]):
    t_ns: int
    item: T


@dataclass(frozen=True)
class Pair(Generic[T]):
    left: Stamped[T]
    right: Stamped[T]

    @property
    def skew_ns(self) -> int:
        """right minus left."""
        return self.right.t_ns - self.left.t_ns


class StereoPairer(Generic[T]):
    """Online pairing of two streams; counts ``pairs``, ``unpaired_left``, ``unpaired_right``.

    ``push`` returns the pairs a frame completes (usually none or one) in time order. A pair
    is handed out as soon as both halves are in, so after a reordered arrival a pair can be
    older than the one before it.
    """

    def __init__(self, max_skew_ns: int, hold_ns: int | None = None, depth: int = DEPTH,
                 counters: Counter[str] | None = None) -> None:
        if max_skew_ns <= 0 or depth < 1:
            raise ValueError("max_skew_ns must be > 0 and depth >= 1")
        self.max_skew_ns = int(max_skew_ns)
        self.hold_ns = max(4 * self.max_skew_ns, MIN_HOLD_NS) if hold_ns is None else hold_ns
        self.depth = depth
        self.counters: Counter[str] = Counter() if counters is None else counters
        self._buf: dict[Side, list[tuple[int, int, T]]] = {"left": [], "right": []}
        self._newest: dict[Side, int | None] = {"left": None, "right": None}
        self._seen: dict[Side, deque[int]] = {"left": deque(maxlen=2 * depth),
                                              "right": deque(maxlen=2 * depth)}
        self._seq = 0
        self.skews_ns: deque[int] = deque(maxlen=64)  # right - left of recent pairs
        self.misses_ns: deque[int] = deque(maxlen=64)  # nearest other-side gap of lost frames

    def push(self, side: Side, t_ns: int, item: T) -> list[Pair[T]]:
        if side not in self._buf:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self._seq += 1
        bisect.insort(self._buf[side], (int(t_ns), self._seq, item))
        self._seen[side].append(int(t_ns))
        newest = self._newest[side]
        self._newest[side] = t_ns if newest is None else max(newest, t_ns)
        pairs = self._match()
        self._expire()
        return pairs

    def pending(self, side: Side) -> int:
        return len(self._buf[side])

    def _match(self) -> list[Pair[T]]:
        lb, rb = self._buf["left"], self._buf["right"]
        if not lb or not rb:
            return []
        il, ir = pair_times([x[0] for x in lb], [x[0] for x in rb], self.max_skew_ns)
        if len(il) == 0:
            return []
        out = [Pair(Stamped(lb[i][0], lb[i][2]), Stamped(rb[j][0], rb[j][2]))
               for i, j in zip(il.tolist(), ir.tolist(), strict=True)]
        for i in sorted(il.tolist(), reverse=True):
            del lb[i]
        for j in sorted(ir.tolist(), reverse=True):
            del rb[j]
        self.counters["pairs"] += len(out)
        self.skews_ns.extend(p.skew_ns for p in out)
        return out

    def _expire(self) -> None:
        for side, other in (("left", "right"), ("right", "left")):
            buf: list[tuple[int, int, T]] = self._buf[side]  # type: ignore[index]
            n = max(0, len(buf) - self.depth)
            newest_other = self._newest[other]  # type: ignore[index]
            if newest_other is not None:
                horizon = newest_other - self.max_skew_ns - self.hold_ns
                while n < len(buf) and buf[n][0] < horizon:  # sorted: a prefix is too old
                    n += 1
            if n:
                self._lost(side, [x[0] for x in buf[:n]])  # type: ignore[arg-type]
                del buf[:n]

    def _lost(self, side: Side, times: Sequence[int]) -> None:
        self.counters[f"unpaired_{side}"] += len(times)
        seen = self._seen["right" if side == "left" else "left"]
        if seen:
            ref = np.sort(np.fromiter(seen, dtype=np.int64))
            t = np.asarray(times, dtype=np.int64)
            gap = ref[_nearest(ref, t)] - t  # other minus this side
            self.misses_ns.extend((gap if side == "left" else -gap).tolist())

    def miss_offset_ms(self) -> float | None:
        """Median right-minus-left gap of recently lost frames (a clock offset shows here)."""
        if len(self.misses_ns) < 3:
            return None
        return float(np.median(np.asarray(self.misses_ns))) / 1e6
