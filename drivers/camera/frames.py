"""The camera image message and the I/O-free pieces of the camera driver.

``MjpegReader`` cuts a multipart/x-mixed-replace HTTP body into JPEG payloads; ``JpegDecoder``
turns payloads into frames (the ``Decoder`` replay feeds recorded ``frames`` into).
"""

from __future__ import annotations

from collections import Counter
from typing import BinaryIO

import cv2
import numpy as np

from edge.messages import Encoding, ImageFrame, Message, TimeQuality

MAX_PART = 32 * 1024 * 1024  # no JPEG part is larger; a bigger Content-Length is garbage


def convert(image: np.ndarray, encoding: Encoding) -> np.ndarray | None:
    """``image`` in ``encoding``, or None when it cannot be (a corrupt frame)."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        return None
    if encoding == "mono16":
        if image.dtype == np.uint16 and image.ndim == 2:
            return image
        if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 2:
            return np.ascontiguousarray(image).view("<u2")[..., 0]  # raw Y16 as 2 bytes/px
        return None
    if image.dtype != np.uint8:
        return None
    if image.ndim == 3 and image.shape[2] not in (1, 3, 4):
        return None
    if encoding == "mono8":
        if image.ndim == 3:
            code = {1: None, 3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}[image.shape[2]]
            image = image[..., 0] if code is None else cv2.cvtColor(image, code)
        return image
    if image.ndim == 2 or image.shape[2] == 1:
        return cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2BGR)
    return image if image.shape[2] == 3 else cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)


def split_frames(sensor: str, t_ns: int, image: np.ndarray, encoding: Encoding,
                 quality: TimeQuality, frame_id: int, side_by_side: bool) -> list[ImageFrame]:
    """One frame, or for a side-by-side stereo stream the ``/left`` and ``/right`` halves."""
    if not side_by_side:
        return [ImageFrame(sensor, t_ns, image, encoding, quality, frame_id)]
    half = image.shape[1] // 2
    return [ImageFrame(f"{sensor}/left", t_ns, image[:, :half], encoding, quality, frame_id),
            ImageFrame(f"{sensor}/right", t_ns, image[:, half:2 * half], encoding, quality,
                       frame_id)]


class JpegDecoder:
    """JPEG payloads (one per ``frames`` chunk) -> ImageFrames; undecodable ones are counted
    in ``counters["corrupt_frames"]`` and dropped, as are frames of the wrong size."""

    def __init__(self, sensor: str, encoding: Encoding = "bgr8", side_by_side: bool = False,
                 size: tuple[int, int] | None = None, counters: Counter[str] | None = None,
                 quality: TimeQuality = TimeQuality.HOST) -> None:
        self.sensor, self.encoding, self.side_by_side = sensor, encoding, side_by_side
        self.size = size  # (width, height) expected; None = whatever the first frame has
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.quality = quality
        self.frame_id = 0

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        if stream != "frames":
            self.counters["unknown_stream"] += 1
            return []
        flag = cv2.IMREAD_GRAYSCALE if self.encoding == "mono8" else cv2.IMREAD_COLOR
        img = cv2.imdecode(np.frombuffer(payload, np.uint8), flag) if payload else None
        return list[Message](self.accept(img, rx_ns))

    def accept(self, img: np.ndarray | None, t_ns: int) -> list[ImageFrame]:
        """A decoded (or captured) image -> frames; None or a wrong shape is counted."""
        out = None if img is None else convert(img, self.encoding)
        if out is None:
            self.counters["corrupt_frames"] += 1
            return []
        if self.size is None:
            self.size = (out.shape[1], out.shape[0])
        elif (out.shape[1], out.shape[0]) != self.size:
            self.counters["wrong_size_frames"] += 1
            return []
        self.counters["frames"] += 1
        self.frame_id += 1
        return split_frames(self.sensor, t_ns, out, self.encoding, self.quality,
                            self.frame_id, self.side_by_side)


class MjpegReader:
    """Parts of a multipart/x-mixed-replace body read from a blocking file object.

    Parts carry a Content-Length (as every camera we know sends); without one the part ends
    at the next boundary line. ``next_part`` raises EOFError when the stream ends.
    """

    def __init__(self, fp: BinaryIO, boundary: str) -> None:
        self.fp = fp
        self.boundary = b"--" + boundary.encode("latin-1").removeprefix(b"--")
        self._pending_boundary = False

    def _line(self) -> bytes:
        line = self.fp.readline(65536)
        if not line:
            raise EOFError("MJPEG stream ended")
        return line

    def next_part(self) -> bytes:
        if not self._pending_boundary:
            while not self._line().rstrip().startswith(self.boundary):
                pass
        self._pending_boundary = False
        length = None
        while (line := self._line().strip()):
            key, _, value = line.partition(b":")
            if key.strip().lower() == b"content-length":
                try:
                    length = int(value.strip())
                except ValueError:
                    length = None
        if length is not None and 0 <= length <= MAX_PART:
            body = self.fp.read(length)
            if len(body) < length:
                raise EOFError("MJPEG stream ended inside a part")
            return body
        chunks: list[bytes] = []
        size = 0
        while True:
            line = self._line()
            if line.rstrip().startswith(self.boundary):
                self._pending_boundary = True
                break
            chunks.append(line)
            size += len(line)
            if size > MAX_PART:
                chunks = []
                size = 0
        return b"".join(chunks).removesuffix(b"\r\n")


def boundary_of(content_type: str) -> str | None:
    """The boundary parameter of a multipart Content-Type header, if any."""
    kind, _, params = content_type.partition(";")
    if kind.strip().lower() != "multipart/x-mixed-replace":
        return None
    for p in params.split(";"):
        k, _, v = p.strip().partition("=")
        if k.lower() == "boundary" and v:
            return v.strip().strip('"')
    return None
