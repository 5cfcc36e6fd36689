"""Camera payloads -> ImageFrames, with no I/O: what the live driver and replay share.

Per payload: decode (JPEG or PNG, by magic bytes), check the pixel format and size, stamp the
capture time (host, trigger or header: ``drivers.camera.trigger``), pair the two streams of a
stereo pair (``drivers.camera.pairing``), rectify or undistort (``drivers.camera.rectify``).

Recorded streams: ``frames`` (the left or only camera's image payloads), ``right`` (the right
camera's), ``stamps`` / ``right_stamps`` (the ``X-Timestamp`` value that came with the next
payload of that side, recorded just before it). Replay feeds them in recorded order, so
header times come back exactly; trigger times are re-snapped from the receive times.

Malformed input is counted and dropped: ``corrupt_frames`` (not an image), ``wrong_pixel_format``
(e.g. 8-bit data when thermal16 is configured; warned once), ``wrong_size_frames`` (another
size than the first frame's or the configured one), ``calibration_size_mismatch`` (frames of
another size than the calibration: ``problem`` says so, warned once, and the live driver
raises it as a DriverError), ``bad_header_stamps``, ``unknown_stream``.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from drivers.camera.frames import convert, decode_image, describe_pixels
from drivers.camera.options import CameraOptions
from drivers.camera.pairing import Side, StereoPairer
from drivers.camera.rectify import Rectifier
from drivers.camera.trigger import Stamper, parse_stamp
from edge.messages import ImageFrame, Message, TimeQuality

_LOG = logging.getLogger(__name__)
FRAME_STREAM: dict[Side, str] = {"left": "frames", "right": "right"}
STAMP_STREAM: dict[Side, str] = {"left": "stamps", "right": "right_stamps"}
_BY_STREAM: dict[str, tuple[Side, bool]] = {
    **{s: (side, False) for side, s in FRAME_STREAM.items()},
    **{s: (side, True) for side, s in STAMP_STREAM.items()}}


@dataclass(frozen=True)
class _Shot:
    t_ns: int
    quality: TimeQuality
    image: np.ndarray


class CameraDecoder:
    """Frames for one camera (mono, side-by-side or a two-stream pair); thread-safe, so the
    live driver's two reader threads share one (decoding and remapping run outside the lock)."""

    def __init__(self, sensor: str, opts: CameraOptions, rectifier: Rectifier | None = None,
                 counters: Counter[str] | None = None) -> None:
        self.sensor, self.opts, self.rectifier = sensor, opts, rectifier
        self.encoding = opts.encoding
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.stamper = Stamper.from_options(opts, self.counters, sensor)
        self.pairer: StereoPairer[_Shot] | None = \
            StereoPairer(opts.skew_ns, counters=self.counters) if opts.right is not None else None
        right = opts.right_source()
        self.sizes: dict[Side, tuple[int, int] | None] = {
            "left": opts.size, "right": None if right is None else right.size}
        self.offset_ns = {"left": 0, "right": round(opts.right_offset_ms * 1e6)}
        self.frame_id = 0
        self.problem: str | None = None  # the last configuration mismatch seen in the data
        self._pending: dict[Side, int | None] = {"left": None, "right": None}
        self._warned: set[str] = set()
        self._lock = threading.Lock()

    # -- the Decoder protocol (replay, and the live MJPEG path) ------------------------------

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        kind = _BY_STREAM.get(stream)
        if kind is None or (kind[0] == "right" and self.pairer is None):
            self.count("unknown_stream")
            return []
        side, is_stamp = kind
        if is_stamp:
            stamp = parse_stamp(payload)
            with self._lock:
                self._pending[side] = stamp
                if stamp is None:
                    self.counters["bad_header_stamps"] += 1
            return []
        img = decode_image(payload, self.encoding) if payload else None
        with self._lock:
            header, self._pending[side] = self._pending[side], None
        return list[Message](self.accept(img, rx_ns, side, header))

    # -- live capture (already decoded) ------------------------------------------------------

    def count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counters[key] += n

    def accept(self, img: np.ndarray | None, rx_ns: int, side: Side = "left",
               header_ns: int | None = None) -> list[ImageFrame]:
        """A decoded (or captured) image -> frames; None or a wrong format/size is counted."""
        with self._lock:
            shot = self._check(img, side)
            if shot is None:
                return []
            off = self.offset_ns[side]
            t, q = self.stamper.stamp(rx_ns - off,
                                      None if header_ns is None else header_ns - off, side)
            jobs: list[tuple[int, _Shot, _Shot | None]] = []
            if self.pairer is None:
                self.frame_id += 1
                jobs.append((self.frame_id, _Shot(t, q, shot), None))
            else:
                for p in self.pairer.push(side, t, _Shot(t, q, shot)):
                    self.frame_id += 1
                    jobs.append((self.frame_id, p.left.item, p.right.item))
            self.counters["frames"] += 1
        return [f for fid, a, b in jobs for f in self._frames(fid, a, b)]

    def _check(self, img: np.ndarray | None, side: Side) -> np.ndarray | None:
        if img is None:
            self.counters["corrupt_frames"] += 1
            return None
        out = convert(img, self.encoding)
        if out is None:
            self.counters["wrong_pixel_format"] += 1
            self._warn_once("format", f"{self.sensor}: {describe_pixels(img)} frames do not fit "
                            f"mode {self.opts.mode!r} ({self.encoding}); they are dropped")
            return None
        size = (out.shape[1], out.shape[0])
        want = self.sizes[side]
        if want is None:
            self.sizes[side] = want = size
        if size != want:
            self.counters["wrong_size_frames"] += 1
            return None
        if self.rectifier is not None:
            eye = (size[0] // 2, size[1]) if self.opts.side_by_side else size
            if eye != self.rectifier.size:
                self.counters["calibration_size_mismatch"] += 1
                cw, ch = self.rectifier.size
                self.problem = (f"{self.sensor}: calibration {self.rectifier.source} is for "
                                f"{cw}x{ch} images but the {side} camera gives "
                                f"{eye[0]}x{eye[1]}; frames are not rectified and dropped")
                self._warn_once("calibration", self.problem)
                return None
        return out

    def _warn_once(self, key: str, msg: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            _LOG.warning("%s", msg)

    def _frames(self, fid: int, a: _Shot, b: _Shot | None) -> list[ImageFrame]:
        """ImageFrames of one mono shot, one side-by-side shot or one pair, remapped."""
        rect = self.rectifier
        if b is None and not self.opts.side_by_side:
            img = rect.undistort(a.image) if rect is not None else a.image
            return [self._frame(self.sensor, a.t_ns, a.quality, img, fid)]
        if b is None:
            half = a.image.shape[1] // 2
            left, right = a.image[:, :half], a.image[:, half:2 * half]
            b = a
        else:
            left, right = a.image, b.image
        if rect is not None:
            left, right = rect.rectify_pair(left, right)
        return [self._frame(f"{self.sensor}/left", a.t_ns, a.quality, left, fid),
                self._frame(f"{self.sensor}/right", b.t_ns, b.quality, right, fid)]

    def _frame(self, sensor: str, t: int, q: TimeQuality, img: np.ndarray,
               fid: int) -> ImageFrame:
        return ImageFrame(sensor, t, img, self.encoding, q, fid, self.opts.kelvin)

    def unpaired_hint(self) -> str:
        """Why no pair came out lately, for the stall message ('' when nothing to say)."""
        if self.pairer is None:
            return ""
        c = self.counters
        if not (c["unpaired_left"] or c["unpaired_right"]):
            return ""
        text = (f"; {c['unpaired_left']} left and {c['unpaired_right']} right frames unpaired "
                f"(max_skew_ms {self.opts.skew_ns / 1e6:g})")
        gap = self.pairer.miss_offset_ms()
        if gap is not None and abs(gap) > self.opts.skew_ns / 1e6:
            text += (f"; the right camera's times run {gap:+.1f} ms from the left's: try "
                     f"right_offset_ms: {self.opts.right_offset_ms + gap:.1f}")
        return text
