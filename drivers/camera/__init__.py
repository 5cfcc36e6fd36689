"""Camera driver plugin: V4L2, GStreamer, RTSP/HTTP MJPEG streams or files via OpenCV."""

from __future__ import annotations

from typing import Any

from drivers.camera.decoder import CameraDecoder
from drivers.camera.driver import CameraDriver, gstreamer_available, open_capture
from drivers.camera.frames import MjpegReader, Part, decode_image
from drivers.camera.options import CameraOptions, SourceOptions, TriggerOptions
from drivers.camera.pairing import StereoPairer, pair_times
from drivers.camera.rectify import Rectifier, load_calibration
from drivers.camera.trigger import Stamper, TriggerClock
from edge.hookspecs import hookimpl
from edge.messages import ImageFrame

__all__ = ["CameraDecoder", "CameraDriver", "CameraOptions", "ImageFrame", "MjpegReader",
           "Part", "Rectifier", "SourceOptions", "Stamper", "StereoPairer", "TriggerClock",
           "TriggerOptions", "decode_image", "gstreamer_available", "load_calibration",
           "open_capture", "pair_times"]


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("camera", CameraDriver, options=CameraOptions,
                summary="camera via OpenCV: V4L2 device, GStreamer, RTSP/HTTP MJPEG/PNG, file; "
                        "visual or thermal (16-bit radiometric), side-by-side or two-stream "
                        "stereo, rectified; host, trigger or header time stamps")
