"""I/O-free pieces of the camera driver: multipart parts and image payloads.

``MjpegReader`` cuts a multipart/x-mixed-replace HTTP body into parts (body, Content-Type,
headers such as ``X-Timestamp``); ``decode_image`` turns a JPEG or PNG payload (told apart by
their magic bytes, so a recorded payload decodes the same way on replay) into an array, and
``convert`` brings it to the configured encoding or says it cannot (a wrong pixel format).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import BinaryIO

import cv2
import numpy as np

from edge.messages import Encoding

MAX_PART = 32 * 1024 * 1024  # no image part is larger; a bigger Content-Length is garbage
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8"


def image_kind(payload: bytes) -> str | None:
    """'png', 'jpeg' or None, from the payload's first bytes."""
    if payload.startswith(PNG_MAGIC):
        return "png"
    if payload.startswith(JPEG_MAGIC):
        return "jpeg"
    return None


def decode_image(payload: bytes, encoding: Encoding) -> np.ndarray | None:
    """A JPEG or PNG payload as OpenCV decodes it, or None (not an image, or corrupt).

    PNG is read unchanged (16-bit greyscale radiometric counts stay uint16); JPEG as grey
    for mono8, colour for bgr8, and unchanged for mono16 (then 8-bit: a wrong format).
    """
    kind = image_kind(payload)
    if kind is None:
        return None
    if kind == "png" or encoding == "mono16":
        flag = cv2.IMREAD_UNCHANGED
    else:
        flag = cv2.IMREAD_GRAYSCALE if encoding == "mono8" else cv2.IMREAD_COLOR
    try:
        img = cv2.imdecode(np.frombuffer(payload, np.uint8), flag)
    except cv2.error:
        return None
    return img if isinstance(img, np.ndarray) and img.size else None


def describe_pixels(image: np.ndarray) -> str:
    """'8-bit 3-channel' and the like, for messages."""
    ch = 1 if image.ndim == 2 else image.shape[2]
    return f"{image.dtype.itemsize * 8}-bit {ch}-channel"


def convert(image: np.ndarray, encoding: Encoding) -> np.ndarray | None:
    """``image`` in ``encoding``, or None when its pixel format cannot be."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        return None
    if encoding == "mono16":
        if image.dtype == np.uint16 and image.ndim == 2:
            return image
        if image.dtype == np.uint16 and image.ndim == 3 and image.shape[2] == 1:
            return image[..., 0]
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


@dataclass(frozen=True)
class Part:
    """One multipart part: its body and its headers (names lower-case)."""

    body: bytes
    headers: dict[str, str] = field(default_factory=dict)

    @property
    def content_type(self) -> str:
        """The media type, lower-case, without parameters ('' when absent)."""
        return self.headers.get("content-type", "").partition(";")[0].strip().lower()

    @property
    def is_image(self) -> bool:
        """An image part, or one that does not say (cameras that omit Content-Type)."""
        return self.content_type in ("", "application/octet-stream") or \
            self.content_type.startswith("image/")


class MjpegReader:
    """Parts of a multipart/x-mixed-replace body read from a blocking file object.

    Parts carry a Content-Length (as every camera we know sends); without one the part ends
    at the next boundary line. ``read_part`` raises EOFError when the stream ends.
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

    def read_part(self) -> Part:
        """The next part, body and headers."""
        if not self._pending_boundary:
            while not self._line().rstrip().startswith(self.boundary):
                pass
        self._pending_boundary = False
        headers: dict[str, str] = {}
        while (line := self._line().strip()):
            key, _, value = line.partition(b":")
            headers[key.strip().lower().decode("latin-1")] = value.strip().decode("latin-1")
        try:
            length: int | None = int(headers.get("content-length", ""))
        except ValueError:
            length = None
        if length is not None and 0 <= length <= MAX_PART:
            body = self.fp.read(length)
            if len(body) < length:
                raise EOFError("MJPEG stream ended inside a part")
            return Part(body, headers)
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
        return Part(b"".join(chunks).removesuffix(b"\r\n"), headers)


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
