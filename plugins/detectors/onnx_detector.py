"""The "onnx" 2D detector: YOLOv8 / YOLOv7 ONNX exports on onnxruntime.

Execution providers come from the profile in order of preference; the first one this
onnxruntime build offers is used, and a fallback is logged. Class names come from the
``class_names`` option, else the model's ``names`` metadata (Ultralytics writes a dict
literal), else ``class_<id>``.
"""

from __future__ import annotations

import ast
import logging
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from edge.errors import EdgeError
from edge.hookspecs import hookimpl
from edge.perception.detection2d import (
    DEFAULT_DETECTOR_MODEL,
    Box2D,
    decode,
    detect_layout,
    letterbox,
    to_blob,
    to_boxes,
)

_LOG = logging.getLogger(__name__)

DEFAULT_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


class DetectorError(EdgeError):
    """A detector cannot run: missing, truncated or unsupported model, no usable provider."""


class OnnxDetectorOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    model: Path = Field(DEFAULT_DETECTOR_MODEL, description="path of the .onnx file "
                        "(default: the shipped detector trained on simulated renders)")
    providers: list[str] = Field(list(DEFAULT_PROVIDERS),
                                 description="execution providers, most preferred first")
    input_size: int | tuple[int, int] | None = Field(
        None, description="network input (h, w) or square side; default: from the model")
    score_threshold: float = Field(0.25, ge=0.0, le=1.0)
    iou_threshold: float = Field(0.45, ge=0.0, le=1.0)
    max_det: int = Field(300, ge=1)
    class_names: list[str] | dict[int, str] | None = Field(
        None, description="override the model's class names")
    intra_op_threads: int = Field(1, ge=0, description="0 lets onnxruntime choose")
    layout: Literal["auto", "yolov8", "yolov8_nms", "yolov7_e2e", "yolov7_raw",
                    "efficient_nms"] = "auto"


def parse_names(text: str) -> dict[int, str]:
    """Ultralytics' ``names`` metadata (``"{0: 'boat', 1: 'buoy'}"``) or a list literal."""
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return {}
    if isinstance(value, dict):
        return {int(k): str(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return {i: str(v) for i, v in enumerate(value)}
    return {}


def choose_providers(wanted: list[str], available: list[str]) -> list[str]:
    """The wanted providers this build has, in the wanted order; logs when the first is missing."""
    usable = [p for p in wanted if p in available]
    if not usable:
        raise DetectorError(f"none of the execution providers {wanted} is available "
                            f"(this onnxruntime offers {available})")
    if usable[0] != wanted[0]:
        _LOG.warning("execution provider %s is not available; falling back to %s",
                     wanted[0], usable[0])
    return usable


class OnnxDetector:
    """Letterbox -> onnxruntime -> decode -> NMS -> boxes in the original image."""

    def __init__(self, options: OnnxDetectorOptions) -> None:
        import onnxruntime as ort

        self.options = options
        path = Path(options.model)
        if not path.is_file():
            raise DetectorError(f"detector model {path} does not exist")
        so = ort.SessionOptions()
        so.intra_op_num_threads = options.intra_op_threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        providers = choose_providers(list(options.providers), ort.get_available_providers())
        try:
            self.session = ort.InferenceSession(str(path), sess_options=so, providers=providers)
        except Exception as exc:  # ORT raises its own pybind types (InvalidProtobuf, Fail, ...)
            raise DetectorError(f"detector model {path} cannot be loaded "
                                f"(truncated or not an ONNX model?): {exc}") from exc
        active = self.session.get_providers()
        if active and active[0] != providers[0]:
            _LOG.warning("execution provider %s failed to initialise; running on %s",
                         providers[0], active[0])
        self.provider = active[0] if active else providers[0]
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise DetectorError(f"detector model {path} must have one NCHW image input, "
                                f"has {[(i.name, i.shape) for i in inputs]}")
        self.input_name = inputs[0].name
        self.input_size = self._input_size(inputs[0].shape)
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.output_names = [o.name for o in self.session.get_outputs()]
        shapes = {o.name: o.shape for o in self.session.get_outputs()}
        try:
            self.layout = (options.layout if options.layout != "auto"
                           else detect_layout(shapes, meta))
        except ValueError as exc:
            raise DetectorError(f"detector model {path}: {exc}") from exc
        names = options.class_names
        if names is None:
            self.class_names = parse_names(meta.get("names", ""))
        elif isinstance(names, dict):
            self.class_names = dict(names)
        else:
            self.class_names = dict(enumerate(names))
        _LOG.info("detector %s: layout %s, input %s, provider %s, %d class names",
                  path.name, self.layout, self.input_size, self.provider, len(self.class_names))

    def _input_size(self, shape: list[Any]) -> tuple[int, int]:
        size = self.options.input_size
        if size is not None:
            return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        h, w = shape[2], shape[3]
        if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
            return h, w
        return 640, 640

    def detect(self, image: np.ndarray) -> list[Box2D]:
        """Detections in ``image`` (BGR uint8 HxWx3; a grayscale HxW frame is expanded)."""
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected a BGR uint8 HxWx3 image, got {image.dtype} {image.shape}")
        canvas, lb = letterbox(image, self.input_size)
        outs = self.session.run(self.output_names, {self.input_name: to_blob(canvas)})
        o = self.options
        d = decode(self.layout, dict(zip(self.output_names, outs, strict=True)), o.score_threshold,
                   o.iou_threshold, o.max_det)
        return to_boxes(d, lb, self.class_names)


def make_detector(options: OnnxDetectorOptions | dict[str, Any]) -> OnnxDetector:
    """Factory: options as the model or as the profile's mapping."""
    if not isinstance(options, OnnxDetectorOptions):
        options = OnnxDetectorOptions.model_validate(options)
    return OnnxDetector(options)


def _thermal_factory(options: Any) -> Any:
    from plugins.detectors.thermal_hotspot import make_detector as make_thermal

    return make_thermal(options)


DETECTORS = {"onnx": make_detector, "thermal_hotspot": _thermal_factory}


@hookimpl
def edge_register_detectors(catalog: Any) -> None:
    catalog.add("onnx", make_detector, options=OnnxDetectorOptions,
                summary="YOLOv8/YOLOv7 ONNX export on onnxruntime (TensorRT, CUDA, CPU)")
