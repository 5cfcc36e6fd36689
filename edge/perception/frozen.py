"""Frozen image streams: a camera that keeps sending frames whose pixels no longer change.

A stuck sensor, a hung ISP or an encoder repeating its last picture still delivers frames
on time, with fresh timestamps, so nothing downstream sees it as dead. Every real sensor has
noise (a thermal core's NETD is tens of millikelvin, a few counts of 0.01 K), so two
exposures never match pixel for pixel; a frame identical to the previous one (a strided
sample of its pixels, hashed) is a repeat. A stream is frozen once its frames have repeated
for ``hold_s`` of their own time, so the short freeze of a thermal camera's flat-field
correction (a few tenths of a second) is ridden out; the first changed frame thaws it.
A simulator rendering a still scene without sensor noise looks frozen too: give it noise.
"""

from __future__ import annotations

import zlib
from collections import Counter
from dataclasses import dataclass

import numpy as np

from edge.messages import ImageFrame

SAMPLE_STEP = 4  # every 4th row and column: ~20k pixels of a 640 x 512 frame


@dataclass
class _State:
    ident: tuple[int, int]
    signature: int
    since_ns: int  # time of the first frame with this signature
    frozen: bool = False


class FrozenStreams:
    """Per image stream: is it frozen? ``counters`` counts frames judged frozen per stream
    (``frozen_frames``) and the times a stream froze (``freezes``)."""

    def __init__(self, hold_s: float = 1.0) -> None:
        self.hold_ns = int(hold_s * 1e9)
        self._state: dict[str, _State] = {}
        self.frozen_frames: Counter[str] = Counter()
        self.freezes: Counter[str] = Counter()

    def check(self, stream: str, frame: ImageFrame) -> bool:
        """True when ``frame`` is part of a freeze of ``stream``. The same frame seen again
        (a slow camera read by faster ticks) is judged once."""
        ident = (int(frame.frame_id), int(frame.t_ns))
        st = self._state.get(stream)
        if st is not None and st.ident == ident:
            return st.frozen
        sample = np.ascontiguousarray(frame.image[::SAMPLE_STEP, ::SAMPLE_STEP])
        sig = zlib.crc32(sample.tobytes())
        if st is None or sig != st.signature:
            self._state[stream] = _State(ident, sig, int(frame.t_ns))
            return False
        st.ident = ident
        was = st.frozen
        st.frozen = int(frame.t_ns) - st.since_ns >= self.hold_ns
        if st.frozen:
            self.frozen_frames[stream] += 1
            if not was:
                self.freezes[stream] += 1
        return st.frozen

    def is_frozen(self, stream: str) -> bool:
        st = self._state.get(stream)
        return st is not None and st.frozen
