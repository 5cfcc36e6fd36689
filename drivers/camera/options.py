"""The camera driver's options: one source (or a left and a ``right`` one), the pixel mode,
time stamping, stereo pairing and the calibration that rectifies.

Every check here runs at ``edge check-config`` time; the calibration files themselves are read
when the driver is built (``drivers.camera.rectify``).
"""

from __future__ import annotations

from typing import ClassVar, Literal
from urllib.parse import urlsplit

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from edge.config import Mount
from edge.messages import Encoding
from edge.perception.camera_model import CalibrationError, StereoCamera
from edge.perception.camera_rig import CameraFacts, CameraKind, CameraRig, mono_rig, stereo_rig

Mode = Literal["visual", "thermal8", "thermal16"]
TimeSource = Literal["host", "trigger", "header"]
ENCODING: dict[str, Encoding] = {"visual": "bgr8", "thermal8": "mono8", "thermal16": "mono16"}
NS = 1_000_000_000
DEFAULT_SKEW_MS = 10.0  # two-stream pairing tolerance when neither fps nor a trigger is known
TRIGGER_SKEW_MS = 5.0  # ... and when both cameras are labelled by the same trigger


class SourceOptions(BaseModel):
    """Exactly one source: ``device``, ``gstreamer``, ``url`` or ``file``.

    The ``right`` block of a two-stream stereo pair is one of these; its ``width``,
    ``height``, ``fps`` and ``fourcc`` default to the left camera's.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    device: str | None = Field(None, description="V4L2 device, e.g. /dev/video0")
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    fps: float | None = Field(None, gt=0)
    fourcc: str | None = Field(None, description="pixel format, e.g. MJPG, YUYV, Y16 ")
    gstreamer: str | None = Field(None, description="pipeline ending in appsink")
    url: str | None = Field(None, description="rtsp://, http:// (MJPEG) ...")
    file: str | None = None

    @field_validator("fourcc")
    @classmethod
    def _fourcc(cls, v: str | None) -> str | None:
        if v is not None and (len(v) != 4 or not v.isascii()):
            raise ValueError(f"fourcc is four ASCII characters, got {v!r}")
        return v

    @field_validator("url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        if v is not None and urlsplit(v).scheme not in ("rtsp", "rtsps", "http", "https"):
            raise ValueError(f"url must be rtsp://, rtsps://, http:// or https://, got {v!r}")
        return v

    @model_validator(mode="after")
    def _one_source(self) -> SourceOptions:
        n = sum(x is not None for x in (self.device, self.gstreamer, self.url, self.file))
        if n != 1:
            raise ValueError("set exactly one of 'device', 'gstreamer', 'url' or 'file'; "
                             f"got {n}")
        return self

    @property
    def mjpeg_http(self) -> bool:
        """An http(s) URL: read as multipart MJPEG/PNG by the driver itself (and recorded)."""
        return self.url is not None and urlsplit(self.url).scheme in ("http", "https")

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) of the stream when both are configured."""
        return (self.width, self.height) if self.width and self.height else None

    def describe(self) -> str:
        if self.device is not None:
            return f"camera device {self.device}"
        if self.gstreamer is not None:
            return f"GStreamer pipeline {self.gstreamer!r}"
        if self.file is not None:
            return f"video file {self.file}"
        return f"stream {self.url}"


class TriggerOptions(BaseModel):
    """A camera triggered from the PPS-derived clock: pulses at ``phase_s + k / rate_hz``
    after every UTC second (k = 0, 1, ... while below one second)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rate_hz: float = Field(gt=0, le=1000, description="trigger pulses per second")
    phase_s: float = Field(0.0, ge=0, lt=1, description="first pulse after the UTC second")
    latency_ms: float = Field(0.0, ge=0, description="least delay from trigger to frame "
                                                     "arrival (exposure, readout, transfer)")
    max_error_ms: float | None = Field(None, gt=0, description="arrival later than the "
                                       "latency by more than this: not this trigger's frame "
                                       "(default a quarter of the period)")

    @property
    def period_ms(self) -> float:
        return 1000.0 / self.rate_hz

    @property
    def max_error(self) -> float:
        """The tolerance in ms, the default filled in."""
        return self.period_ms / 4 if self.max_error_ms is None else self.max_error_ms

    @model_validator(mode="after")
    def _error_below_period(self) -> TriggerOptions:
        if self.max_error >= self.period_ms:
            raise ValueError(f"max_error_ms ({self.max_error:g}) must be less than the trigger "
                             f"period (1000 / rate_hz = {self.period_ms:g} ms)")
        return self


class CameraOptions(SourceOptions):
    """One camera, a side-by-side stereo stream, or a left source plus a ``right`` one."""

    ROLE: ClassVar[str] = "camera"  # the scheduler expects a camera's images in each bundle

    right: SourceOptions | None = Field(None, description="the right camera of a two-stream "
                                        "stereo pair; frames are paired by time stamp")
    side_by_side: bool = Field(False, description="one stream holding left|right halves")
    mode: Mode = "visual"
    kelvin_gain: float = Field(0.01, gt=0, description="thermal16: K per raw count")
    kelvin_offset: float = Field(0.0, description="thermal16: K at raw 0")
    radiometric: bool = Field(True, description="thermal16: frames carry the kelvin mapping")
    timestamps: TimeSource = Field("host", description="host receive time, the hardware "
                                   "trigger instant, or the stream's X-Timestamp part header")
    trigger: TriggerOptions | None = None
    max_skew_ms: float | None = Field(None, gt=0, description="two streams: most time between "
                                      "a pair's halves (default half a frame period)")
    right_offset_ms: float = Field(0.0, description="two streams: the right camera's times "
                                   "run this much late; subtracted before pairing")
    calibration: str | None = Field(None, description="OpenCV calibration YAML (stereo pair or "
                                    "one camera) or one ROS camera_info YAML")
    calibration_left: str | None = Field(None, description="ROS camera_info of the left camera")
    calibration_right: str | None = Field(None, description="ROS camera_info of the right")
    undistort: bool = Field(False, description="mono camera: undistort with the calibration")
    rectify_alpha: float = Field(0.0, ge=0, le=1, description="stereoRectify's alpha: 0 keeps "
                                 "only valid pixels, 1 keeps every source pixel")
    stall_s: float = Field(3.0, gt=0, description="no frame this long = a stalled camera")
    record_jpeg_quality: int = Field(90, ge=1, le=100, description="recording a device, "
                                     "GStreamer, RTSP or file source: each frame is kept as a "
                                     "JPEG of this quality (thermal16: a lossless 16-bit PNG)")

    @model_validator(mode="after")
    def _consistent(self) -> CameraOptions:
        if self.right is not None and self.side_by_side:
            raise ValueError("'right' (a second stream) and 'side_by_side' exclude each other")
        if self.timestamps == "trigger" and self.trigger is None:
            raise ValueError("timestamps: trigger needs a 'trigger' block (rate_hz, phase_s, "
                             "latency_ms, max_error_ms)")
        if self.trigger is not None and self.timestamps != "trigger":
            raise ValueError(f"'trigger' is set but 'timestamps' is {self.timestamps!r}; "
                             "set timestamps: trigger")
        if self.timestamps == "header":
            for key, src in (("url", self), ("right.url", self.right)):
                if src is not None and not src.mjpeg_http:
                    raise ValueError(f"timestamps: header reads the X-Timestamp part header of "
                                     f"an http(s) MJPEG stream; {key} is not one "
                                     f"({src.describe()})")
        if self.right is None:
            # values, not presence: a recording's configuration holds every default
            for key, unset in (("max_skew_ms", None), ("right_offset_ms", 0.0)):
                if getattr(self, key) != unset:
                    raise ValueError(f"{key!r} applies to a two-stream pair: set 'right'")
        if self.calibration is not None and (self.calibration_left or self.calibration_right):
            raise ValueError("set either 'calibration' or 'calibration_left' and "
                             "'calibration_right', not both")
        if (self.calibration_left is None) != (self.calibration_right is None):
            raise ValueError("'calibration_left' and 'calibration_right' go together")
        if self.calibration_left is not None and not self.stereo:
            raise ValueError("'calibration_left'/'calibration_right' are for a stereo pair: "
                             "set 'right' or 'side_by_side' (or use 'calibration')")
        if self.undistort:
            if not self.has_calibration:
                raise ValueError("'undistort' needs 'calibration'")
            if self.stereo:
                raise ValueError("'undistort' is for a mono camera; a stereo pair with a "
                                 "calibration is rectified")
        return self

    @property
    def stereo(self) -> bool:
        return self.side_by_side or self.right is not None

    @property
    def has_calibration(self) -> bool:
        return self.calibration is not None or self.calibration_left is not None

    @property
    def encoding(self) -> Encoding:
        return ENCODING[self.mode]

    @property
    def kelvin(self) -> tuple[float, float] | None:
        """The (K per count, K at 0) frames carry, or None (not radiometric)."""
        if self.mode == "thermal16" and self.radiometric:
            return (self.kelvin_gain, self.kelvin_offset)
        return None

    def left_source(self) -> SourceOptions:
        return SourceOptions(device=self.device, width=self.width, height=self.height,
                             fps=self.fps, fourcc=self.fourcc, gstreamer=self.gstreamer,
                             url=self.url, file=self.file)

    def right_source(self) -> SourceOptions | None:
        """The right source with the left's width/height/fps/fourcc where it sets none."""
        if self.right is None:
            return None
        inherit = {k: getattr(self, k) for k in ("width", "height", "fps", "fourcc")
                   if getattr(self.right, k) is None}
        return self.right.model_copy(update=inherit)

    @property
    def skew_ns(self) -> int:
        """Two-stream pairing tolerance: ``max_skew_ms``, else 5 ms for trigger times (at most
        half the period), else half the frame period, else 10 ms."""
        if self.max_skew_ms is not None:
            ms = self.max_skew_ms
        elif self.trigger is not None:
            ms = min(TRIGGER_SKEW_MS, self.trigger.period_ms / 2)
        elif self.fps is not None:
            ms = 500.0 / self.fps
        else:
            ms = DEFAULT_SKEW_MS
        return round(ms * 1e6)

    def camera_facts(self) -> CameraFacts:
        """What a fusion strategy's configuration check needs (edge.equip)."""
        return CameraFacts(stereo=self.stereo,
                           kind="thermal" if self.mode.startswith("thermal") else "visual",
                           calibrated=self.has_calibration)

    def camera_rig(self, name: str, mount: Mount) -> CameraRig:
        """The geometry of the frames this driver delivers: a rectified pair, an undistorted
        or a raw mono camera (edge.equip builds it once at start-up). CalibrationError when
        the calibration cannot be read or does not fit the configured size."""
        from drivers.camera.rectify import load_calibration, rectifier_for

        kind: CameraKind = "thermal" if self.mode.startswith("thermal") else "visual"
        rect = rectifier_for(name, self)
        if rect is not None and rect.stereo is not None:
            return stereo_rig(name, mount, rect.stereo, kind)
        if rect is not None and rect.mono is not None:
            return mono_rig(name, mount, rect.mono, kind, undistorted=True)
        if self.calibration is None:
            raise CalibrationError(f"{name}: no calibration configured")
        cal = load_calibration(self.calibration)
        if isinstance(cal, StereoCamera):
            raise CalibrationError(f"{name}: calibration: {self.calibration} is a stereo pair "
                                   "but the camera is mono")
        if self.size is not None and self.size != cal.size:
            raise CalibrationError(f"{name}: calibration {self.calibration} is for "
                                   f"{cal.width}x{cal.height} images but width/height give "
                                   f"{self.size[0]}x{self.size[1]}")
        return mono_rig(name, mount, cal, kind)

    def to_kelvin(self, raw: np.ndarray) -> np.ndarray:
        """Radiometric raw counts -> kelvin (float32), the linear TLinear-style mapping."""
        return (raw.astype(np.float32) * np.float32(self.kelvin_gain)
                + np.float32(self.kelvin_offset))
