"""Camera driver plugin: V4L2, GStreamer, RTSP/HTTP MJPEG streams or files via OpenCV."""

from __future__ import annotations

from typing import Any

from drivers.camera.driver import CameraDriver, CameraOptions, gstreamer_available, open_capture
from drivers.camera.frames import JpegDecoder, MjpegReader
from edge.hookspecs import hookimpl
from edge.messages import ImageFrame

__all__ = ["CameraDriver", "CameraOptions", "ImageFrame", "JpegDecoder", "MjpegReader",
           "gstreamer_available", "open_capture"]


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("camera", CameraDriver, options=CameraOptions,
                summary="camera via OpenCV: V4L2 device, GStreamer, RTSP/HTTP MJPEG, file; "
                        "visual or thermal, side-by-side stereo")
